"""dhoi-bench: physics-aware hand-object interaction reconstruction, benchmarked up to robot policy success."""
from dhoi_bench.core.errors import DhoiError

__version__ = "0.1.0"
__all__ = ["DhoiError", "__version__"]
