"""hydrostat: muscle activations of finite-element muscular hydrostats (the tongue first)."""
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("hydrostat")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"
