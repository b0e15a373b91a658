"""The exception hierarchy: library code raises these, only the CLI turns them into messages."""


class AeromapError(Exception):
    """Root of every error aeromap raises on purpose."""


class InputError(AeromapError, ValueError):
    """A file, folder or argument given by the user is missing, unreadable or inconsistent."""


class PhotoError(InputError):
    """One photo cannot be used; the message names the file and the reason."""


class IncompletePhotoError(PhotoError):
    """A photo file ends early: truncated, or still being written."""


class GeoError(AeromapError):
    """A coordinate reference system or georeference is missing, wrong or incompatible."""


class ReconstructionError(AeromapError):
    """Poses or terrain could not be estimated from the photos."""


class OutputError(AeromapError):
    """An output cannot be written: the disk is full, or a file is in the way of a folder."""


class Interrupted(AeromapError):
    """The user stopped the run (Ctrl-C); the message says where and what was kept."""
