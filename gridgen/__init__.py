"""gridgen: LiDAR logs to evidential (Dempster-Shafer) occupancy-grid sequences."""

from gridgen.config import ConfigError, GridConfig, load_config
from gridgen.errors import FrameError, GridgenError, ReaderError, ShardError
from gridgen.frame import BOX_DTYPE, Frame

__version__ = "0.1.0"

__all__ = [
    "BOX_DTYPE",
    "ConfigError",
    "Frame",
    "FrameError",
    "GridConfig",
    "GridgenError",
    "ReaderError",
    "ShardError",
    "__version__",
    "load_config",
]
