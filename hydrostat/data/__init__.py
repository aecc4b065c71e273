"""Models and tasks from files: hexahedral meshes through meshio, TOML model and task
descriptions, markers at material points, marker trajectories from CSV.

No anatomy in here: a tongue, an octopus arm or a soft actuator are all read the same way.
"""
from .errors import DataFileError
from .markers import Marker, locate
from .meshfile import MeshFile, read_mesh, write_mesh
from .modelfile import read_model, write_model
from .taskfile import MarkerTask, read_task

__all__ = ["DataFileError", "Marker", "locate", "MeshFile", "read_mesh", "write_mesh", "read_model",
           "write_model", "MarkerTask", "read_task"]
