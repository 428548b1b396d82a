"""liplab: corrective 3D reconstruction of lips from monocular video.

Implements Garrido et al., "Corrective 3D Reconstruction of Lips from Monocular
Video", ACM TOG 35(6) (SIGGRAPH Asia 2016). See ARCHITECTURE in the docs and the
README for the pipeline; modules map to paper sections.
"""

__version__ = "0.1.0"

# one BLAS thread per process: bitwise-identical results under any load (see liplab.numerics)
from liplab.numerics import pin_blas_threads as _pin_blas_threads  # noqa: E402

_pin_blas_threads()

# OpenCV and its FFmpeg backend print their own warnings about undecodable images and videos on stderr;
# liplab reports such inputs itself, in one line. (Read when cv2 is first imported, which liplab does lazily.)
import os as _os  # noqa: E402

_os.environ.setdefault("OPENCV_LOG_LEVEL", "SILENT")
_os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
