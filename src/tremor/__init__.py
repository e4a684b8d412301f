"""tremor: hand-tremor measurement from stereo-microscope video."""
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("tremor")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"
