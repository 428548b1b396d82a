"""liplab: corrective 3D reconstruction of lips from monocular video.

Implements Garrido et al., "Corrective 3D Reconstruction of Lips from Monocular
Video", ACM TOG 35(6) (SIGGRAPH Asia 2016). See ARCHITECTURE in the docs and the
README for the pipeline; modules map to paper sections.
"""

__version__ = "0.1.0"

# one BLAS thread per process: bitwise-identical results under any load (see liplab.numerics)
from liplab.numerics import pin_blas_threads as _pin_blas_threads  # noqa: E402

_pin_blas_threads()
