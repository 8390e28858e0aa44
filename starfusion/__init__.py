"""starfusion: celestial navigation from star images.

Conventions (pixels, camera frame, ``up_cam``, rotations, frames, time) are in
``docs/conventions.md``.
"""

__version__ = "0.1.0"
