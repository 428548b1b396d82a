"""The OpenUSD dataset layer (ARCHITECTURE §4): datasets, subjects and takes.

>>> ds = Dataset.create("datasets/demo")
>>> take = ds.add_subject("S1").create_take("T1", fps=30)
>>> take.write_mesh("GroundTruth", points, faces)     # (F, V, 3) cm, (T, 3)
>>> take.save()                                       # atomic
>>> Dataset.open("datasets/demo").subject("S1").take("T1").read_mesh("GroundTruth", 10, 20)

Meshes are selected by a ``which`` string (see :data:`MESH_PATHS`). Frames are
0-based everywhere in the API; frame i is USD time code ``take.start + i``.
"""

from typing import TYPE_CHECKING

from liplab._lazy import lazy_exports

if TYPE_CHECKING:  # what the lazy names below resolve to, for type checkers and the code keys' import closure
    from liplab.dataset.dataset import Dataset  # noqa: F401
    from liplab.dataset.meshio import natural_key  # noqa: F401
    from liplab.dataset.subject import Subject  # noqa: F401
    from liplab.dataset.take import ASSET_KINDS, MESH_PATHS, Take, mesh_path  # noqa: F401

# Lazy (PEP 562): light modules of the package (the manifest's format text, selection helpers) are
# imported by the CLI's parser without loading OpenUSD.
_HOME = {"Dataset": "dataset", "natural_key": "meshio", "Subject": "subject", "ASSET_KINDS": "take",
         "MESH_PATHS": "take", "Take": "take", "mesh_path": "take"}
__all__ = ["ASSET_KINDS", "MESH_PATHS", "Dataset", "Subject", "Take", "mesh_path", "natural_key"]

__getattr__, __dir__ = lazy_exports(__name__, globals(), _HOME)
