"""Small example data sets made by the project's own simulations (each with the script that regenerates it)."""
