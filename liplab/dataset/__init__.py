"""The OpenUSD dataset layer (ARCHITECTURE §4): datasets, subjects and takes.

>>> ds = Dataset.create("datasets/demo")
>>> take = ds.add_subject("S1").create_take("T1", fps=30)
>>> take.write_mesh("GroundTruth", points, faces)     # (F, V, 3) cm, (T, 3)
>>> take.save()                                       # atomic
>>> Dataset.open("datasets/demo").subject("S1").take("T1").read_mesh("GroundTruth", 10, 20)

Meshes are selected by a ``which`` string (see :data:`MESH_PATHS`). Frames are
0-based everywhere in the API; frame i is USD time code ``take.start + i``.
"""

from liplab.dataset.dataset import Dataset
from liplab.dataset.meshio import natural_key
from liplab.dataset.subject import Subject
from liplab.dataset.take import ASSET_KINDS, MESH_PATHS, Take, mesh_path

__all__ = ["ASSET_KINDS", "MESH_PATHS", "Dataset", "Subject", "Take", "mesh_path", "natural_key"]
