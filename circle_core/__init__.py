"""circle_core: the plain library behind circle.

Pure numpy / torch / trimesh code, one module per concept. It never imports prefect, dask or
mlflow (tests/test_layering.py enforces it); flows and tasks wrap what lives here.

Conventions (DESIGN.md): world frame metres, Y up, -Z forward, right-handed; quaternions xyzw;
mocap clock 120 FPS; bodies have 22 joints in SMPL-X order.
"""

__version__ = "0.1.0"
