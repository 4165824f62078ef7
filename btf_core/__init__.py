"""btf_core: compressed BTFs, their files, and the extrapolation of a small measured sample
to a whole material sample from four flatbed scans. Pure Python; never imports bpy."""

from .errors import BTFCancelled, BTFError, BTFFormatError, BTFUnsupportedError, BTFValueError
from .model import BonnHeader, CompressedBTF, Factor
from .sampling import Sampling, dome1, ring_sampling, small_sampling
from .files import read, write

__version__ = "0.1.0"

__all__ = ["BTFCancelled", "BTFError", "BTFFormatError", "BTFUnsupportedError", "BTFValueError",
           "BonnHeader", "CompressedBTF", "Factor", "Sampling", "dome1", "ring_sampling", "small_sampling",
           "read", "write", "__version__"]
