"""Reading, writing, validating and summarising robomimic / MimicGen HDF5 files."""

from .robomimic import read_robomimic, write_robomimic
from .summary import summarize
from .validate import DatasetError, validate_robomimic

__all__ = ["DatasetError", "read_robomimic", "summarize", "validate_robomimic", "write_robomimic"]
