"""swarmguard.bridge: MAVLink links, the consensus gateway, log replay and the command line."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("swarmguard")
except PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0.0.0+unknown"
