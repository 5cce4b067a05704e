"""pyrender (the design card's renderer) on OSMesa (CPU) or EGL, with its compatibility fixes.

pyrender 0.1.45 needs three fixes on this stack (STACK-NOTES, "Rendering"), all applied here, in
:func:`apply_pyrender_fixes`, and nowhere else:

1. numpy 2 removed ``np.infty``, which pyrender uses for mesh bounds: put the alias back.
2. Under OSMesa, PyOpenGL returns a new ctypes pointer object from every ``getContext()`` call;
   pyrender keys its shader cache on it, so the cache never hits and every mesh of every frame
   compiles and leaks a GL program (3-6 FPS, 12 GB resident after 150 frames). Normalise the
   context to the pointer's integer address.
3. pyrender renders into 4x MSAA buffers and resolves depth with a blit, which leaves blended or
   sample-offset depth at silhouettes (cm-m errors). Force 0 samples: depth is ground truth.

``PYOPENGL_PLATFORM`` binds process-wide at PyOpenGL's first import, so the platform must be
chosen before anything imports ``OpenGL``; :func:`prepare_platform` does that or says why not.
"""

from __future__ import annotations

import ctypes
import os
import sys

import numpy as np

from circle_core.errors import DependencyError
from circle_core.render.base import AMBIENT, BACKGROUND_RGB, DIFFUSE, MeshData, RenderBackend, RGBDFrame
from circle_core.render.camera import CameraIntrinsics

PLATFORMS = ("osmesa", "egl")
_PLATFORM_CLASS = {"osmesa": "OSMesaPlatform", "egl": "EGLPlatform"}
_FIXED = False


def bound_platform() -> str | None:
    """The platform PyOpenGL is bound to in this process ('osmesa', 'egl', 'glx', ...) or None."""
    if "OpenGL.platform" not in sys.modules:
        return None
    plat = type(sys.modules["OpenGL.platform"].PLATFORM).__name__
    for name, cls in _PLATFORM_CLASS.items():
        if plat == cls:
            return name
    return plat.replace("Platform", "").lower() or plat


def prepare_platform(platform: str = "osmesa") -> None:
    """Bind PyOpenGL to ``platform`` ('osmesa' or 'egl'), or raise if it is already bound elsewhere."""
    if platform not in PLATFORMS:
        raise DependencyError(f"pyrender platform must be one of {PLATFORMS}, got {platform!r}")
    bound = bound_platform()
    if bound is None:
        if "OpenGL" in sys.modules and os.environ.get("PYOPENGL_PLATFORM", platform) != platform:
            raise DependencyError(
                f"PyOpenGL was imported with PYOPENGL_PLATFORM={os.environ['PYOPENGL_PLATFORM']!r}; "
                f"{platform!r} needs a fresh process")
        os.environ["PYOPENGL_PLATFORM"] = platform
        return
    if bound != platform:
        raise DependencyError(
            f"PyOpenGL is already bound to {bound!r} in this process and cannot switch to "
            f"{platform!r} (PYOPENGL_PLATFORM binds process-wide): render in a subprocess, or set "
            f"PYOPENGL_PLATFORM={platform} before anything imports OpenGL")
    os.environ["PYOPENGL_PLATFORM"] = platform


def _context_address(ctx):
    """A ctypes context pointer as its integer address (hashable, equal across calls)."""
    if ctx is None or isinstance(ctx, int):
        return ctx
    try:
        return ctypes.cast(ctx, ctypes.c_void_p).value
    except (TypeError, ctypes.ArgumentError):
        return getattr(ctx, "value", ctx)


def apply_pyrender_fixes() -> None:
    """The three pyrender fixes of the module docstring (idempotent). Imports pyrender."""
    global _FIXED
    if _FIXED:
        return
    # 1. numpy 2: np.infty is gone
    if not hasattr(np, "infty"):
        np.infty = np.inf
    # 2. OSMesa: one stable key per GL context, so pyrender's shader cache hits
    import OpenGL.contextdata as contextdata

    original_get_context = contextdata.getContext

    def getContext(context=None):  # noqa: N802 - PyOpenGL's name
        return _context_address(original_get_context(context))

    getContext.__wrapped__ = original_get_context
    contextdata.getContext = getContext
    try:
        import pyrender
        import pyrender.renderer as pr_renderer
    except ImportError as e:
        raise DependencyError(
            f"pyrender is not importable ({e}): pip install --no-deps pyrender==0.1.45 "
            "'pyglet<2' freetype-py imageio networkx pillow six (PyOpenGL 3.1.10), and the Debian "
            "packages libosmesa6 libgl1 libgl1-mesa-dri libxrender1 libegl1 libegl-mesa0") from e
    # 3. no MSAA in the main framebuffer: pyrender calls this only there, always with 4 samples
    ms_storage = pr_renderer.glRenderbufferStorageMultisample

    def single_sample_storage(target, samples, internalformat, width, height):
        return ms_storage(target, 0, internalformat, width, height)

    pr_renderer.glRenderbufferStorageMultisample = single_sample_storage
    del pyrender
    _FIXED = True


class PyrenderBackend(RenderBackend):
    """Patched pyrender: scene as one flat-shaded mesh, the body re-added as a new mesh each frame.

    Args:
        intrinsics: the camera.
        platform: 'osmesa' (CPU, no display) or 'egl' (GPU or Mesa's EGL).
    """

    name = "pyrender"

    def __init__(self, intrinsics: CameraIntrinsics, platform: str = "osmesa"):
        super().__init__(intrinsics)
        prepare_platform(platform)
        apply_pyrender_fixes()
        import pyrender
        import trimesh

        self._pyrender, self._trimesh = pyrender, trimesh
        self.platform = platform
        self.name = "pyrender" if platform == "osmesa" else f"pyrender-{platform}"  # as in BACKENDS
        i = intrinsics
        try:
            self._renderer = pyrender.OffscreenRenderer(i.width, i.height)
        except Exception as e:
            raise DependencyError(f"pyrender could not make a {platform} context "
                                  f"({type(e).__name__}: {e})") from e
        self._scene = pyrender.Scene(bg_color=[c / 255.0 for c in BACKGROUND_RGB] + [1.0],
                                     ambient_light=[AMBIENT] * 3)
        # pyrender's IntrinsicsCamera puts pixel centres at u + 0.5; ours are OpenCV (integers)
        cam = pyrender.IntrinsicsCamera(i.fx, i.fy, i.cx + 0.5, i.cy + 0.5, znear=i.near_m, zfar=i.far_m)
        self._cam_node = self._scene.add(cam, pose=np.eye(4))
        light = pyrender.DirectionalLight(color=np.ones(3), intensity=DIFFUSE * np.pi)
        self._light_node = self._scene.add(light, pose=np.eye(4))
        # two-sided like the other backends: scene meshes do not always wind consistently
        self._material = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=[1.0, 1.0, 1.0, 1.0], metallicFactor=0.0, roughnessFactor=1.0,
            doubleSided=True)
        self._static_node = None
        self._dyn_node = None
        self._dyn_faces = None
        self._dyn_colors = None

    def _mesh(self, vertices, faces, colors, smooth: bool):
        """A pyrender mesh with vertex colours and the two-sided material.

        ``Mesh.from_trimesh`` drops vertex colours when given a material, so build the primitive
        here the way it does: flat = vertices unshared per face with face normals.
        """
        tm = self._trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), faces, process=False)
        if smooth:
            positions, normals, color_0, indices = tm.vertices, tm.vertex_normals, colors, faces
        else:
            positions = tm.vertices[faces].reshape(-1, 3)
            normals = np.repeat(tm.face_normals, 3, axis=0)
            color_0, indices = colors[faces].reshape(-1, 3), None
        prim = self._pyrender.Primitive(positions=positions, normals=normals, color_0=color_0,
                                        indices=indices, material=self._material, mode=4)  # 4: TRIANGLES
        return self._pyrender.Mesh([prim])

    def set_static(self, mesh: MeshData) -> None:
        if self._static_node is not None:
            self._scene.remove_node(self._static_node)
            self._static_node = None
        if len(mesh.faces):
            self._static_node = self._scene.add(self._mesh(mesh.vertices, mesh.faces, mesh.colors, smooth=False))

    def set_dynamic(self, faces: np.ndarray, colors: np.ndarray) -> None:
        self._dyn_faces = np.asarray(faces, dtype=np.int64)
        self._dyn_colors = np.asarray(colors, dtype=np.uint8)

    def render(self, T_world_camera: np.ndarray, dynamic_vertices: np.ndarray | None = None) -> RGBDFrame:
        T = np.asarray(T_world_camera, dtype=np.float64)
        self._scene.set_pose(self._cam_node, T)
        self._scene.set_pose(self._light_node, T)  # headlight
        if self._dyn_node is not None:
            self._scene.remove_node(self._dyn_node)
            self._dyn_node = None
        if dynamic_vertices is not None and self._dyn_faces is not None and len(self._dyn_faces):
            self._dyn_node = self._scene.add(self._mesh(dynamic_vertices, self._dyn_faces, self._dyn_colors,
                                                        smooth=True))
        rgb, depth = self._renderer.render(self._scene)
        return RGBDFrame(rgb, depth.astype(np.float32, copy=False))

    def close(self) -> None:
        if getattr(self, "_renderer", None) is not None:
            self._renderer.delete()
            self._renderer = None
