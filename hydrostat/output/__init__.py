"""What a run leaves behind: run records, figures, model pictures, ParaView files, summaries."""
