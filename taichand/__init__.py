"""taichand: markerless 26-DOF hand pose recovery (Oikonomidis, Kyriazis & Argyros, ACCV 2010) in Taichi.

Nothing here initializes Taichi: call :func:`taichand.init` first (apps and tests do).
"""
from . import pose
from .backend import BackendUnavailable, init
from .camera import Camera, CameraRig
from .hand import HandModel
from .shape import HandShape

__all__ = ["init", "BackendUnavailable", "pose", "Camera", "CameraRig", "HandModel", "HandShape"]
__version__ = "0.1.0"
