"""Former home of :class:`~liplab.dataset.dataset.Dataset` and :class:`~liplab.dataset.subject.Subject`, now in
:mod:`liplab.dataset.dataset` and :mod:`liplab.dataset.subject`. Kept only until liplab.dataset.convert imports
them from there; do not use it in new code (``from liplab.dataset import Dataset, Subject``).
"""

from liplab.dataset.dataset import Dataset, dataset_file  # noqa: F401
from liplab.dataset.meshio import natural_key  # noqa: F401
from liplab.dataset.subject import Subject  # noqa: F401
