"""aeromap: aerial mapping and observation with drones."""

import logging

from aeromap.errors import AeromapError, GeoError, InputError, PhotoError, ReconstructionError

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = ["AeromapError", "GeoError", "InputError", "PhotoError", "ReconstructionError", "__version__"]
