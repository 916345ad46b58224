"""taichand: markerless 26-DOF hand pose recovery (Oikonomidis, Kyriazis & Argyros, ACCV 2010) in Taichi.

Nothing here initializes Taichi: call :func:`taichand.init` first (apps and tests do).
"""
import os as _os

if not _os.environ.get("HOME"):
    # Taichi aborts the whole process at import when $HOME is unset (a C++ assertion in
    # get_repo_dir; service managers and stripped environments do that): give it the account's.
    try:
        import pwd as _pwd

        _os.environ["HOME"] = _pwd.getpwuid(_os.getuid()).pw_dir
    except (ImportError, KeyError):
        import tempfile as _tempfile

        _os.environ["HOME"] = _tempfile.gettempdir()

from . import pose  # noqa: E402 (after $HOME: these import Taichi)
from .backend import BackendUnavailable, init  # noqa: E402
from .camera import Camera, CameraRig  # noqa: E402
from .hand import HandModel  # noqa: E402
from .shape import HandShape  # noqa: E402

__all__ = ["init", "BackendUnavailable", "pose", "Camera", "CameraRig", "HandModel", "HandShape"]
__version__ = "0.1.0"
