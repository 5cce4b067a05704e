"""The fast backend: moderngl on a headless EGL context (Mesa llvmpipe on CPU, the GPU driver on GPU).

Why it is fast where pyrender is not: two small shader programs compiled once, the static scene
in one vertex buffer uploaded once (lit per vertex), the body's positions rewritten in place each
frame and drawn first (flat normals from screen-space derivatives: no per-frame normal
computation on the CPU), and colour plus exact linear depth read straight into reused buffers.

Depth is written by the fragment shader as ``-z`` of the camera-space position into a float32
colour attachment: perspective-correct interpolation of an affine quantity is exact, so there is
no z-buffer linearisation error. The ordinary depth buffer only does the visibility test (two
surfaces closer together than its resolution, < 1 mm at 10 m, may swap: an error below that
gap). No MSAA: every pixel is sampled once at its centre, like a ray through it.

On a CPU machine llvmpipe rasterises on ``LP_NUM_THREADS`` threads (default: all cores); where
several processes render at once (Dask workers) or the cores are busy, ``LP_NUM_THREADS=0``
(rasterise on the calling thread) was faster here.
"""

from __future__ import annotations

import numpy as np

from circle_core.errors import DependencyError
from circle_core.render.base import AMBIENT, BACKGROUND_RGB, DIFFUSE, MeshData, RenderBackend, RGBDFrame
from circle_core.render.camera import CameraIntrinsics, gl_projection, view_matrix

# The body: flat shading from screen-space derivatives (no normals to compute on the CPU each
# frame); its pixels are a small share of the image, so the per-pixel cost is small.
_VERTEX_SHADER = """
#version 330
uniform mat4 u_view;
uniform mat4 u_proj;
in vec3 in_pos;
in vec3 in_color;
out vec3 v_cam;
out vec3 v_color;
void main() {
    vec4 cam = u_view * vec4(in_pos, 1.0);
    v_cam = cam.xyz;
    v_color = in_color;
    gl_Position = u_proj * cam;
}
"""

_FRAGMENT_SHADER = f"""
#version 330
in vec3 v_cam;
in vec3 v_color;
layout(location = 0) out vec4 out_color;
layout(location = 1) out float out_depth;
void main() {{
    // flat shading: the triangle's normal from screen-space derivatives of its camera position
    vec3 n = normalize(cross(dFdx(v_cam), dFdy(v_cam)));
    float k = {AMBIENT} + {DIFFUSE} * abs(dot(n, normalize(-v_cam)));
    out_color = vec4(v_color * k, 1.0);
    out_depth = -v_cam.z;
}}
"""

# The static scene: most of the pixels, so the light is computed per vertex (its vertices are
# unshared per face and carry the face normal, so faces stay flat) and the fragment shader only
# writes. Measured here at 640x480: ~20 % less CPU per frame than per-pixel derivatives.
_LIT_VERTEX_SHADER = f"""
#version 330
uniform mat4 u_view;
uniform mat4 u_proj;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
out vec3 v_color;
out float v_depth;
void main() {{
    vec4 cam = u_view * vec4(in_pos, 1.0);
    vec3 n = mat3(u_view) * in_normal;
    v_color = in_color * ({AMBIENT} + {DIFFUSE} * abs(dot(n, normalize(-cam.xyz))));
    v_depth = -cam.z;
    gl_Position = u_proj * cam;
}}
"""

_LIT_FRAGMENT_SHADER = """
#version 330
in vec3 v_color;
in float v_depth;
layout(location = 0) out vec4 out_color;
layout(location = 1) out float out_depth;
void main() {
    out_color = vec4(v_color, 1.0);
    out_depth = v_depth;
}
"""


def create_egl_context():
    """A standalone moderngl context on EGL; raises DependencyError if none can be made."""
    try:
        import moderngl
    except ImportError as e:  # pragma: no cover - moderngl is a pinned dependency
        raise DependencyError(f"moderngl is not installed ({e}): pip install moderngl") from e
    try:
        return moderngl.create_standalone_context(backend="egl", require=330)
    except Exception as e:
        raise DependencyError(
            f"no EGL OpenGL 3.3 context ({type(e).__name__}: {e}); on Debian: apt-get install "
            "libegl1 libegl-mesa0 libgl1-mesa-dri") from e


class ModernglBackend(RenderBackend):
    """moderngl + EGL renderer. See the module docstring for what it does and why."""

    name = "moderngl"

    def __init__(self, intrinsics: CameraIntrinsics, ctx=None):
        super().__init__(intrinsics)
        import moderngl

        self._moderngl = moderngl
        self.ctx = ctx if ctx is not None else create_egl_context()
        self._own_ctx = ctx is None
        W, H = intrinsics.width, intrinsics.height
        self.prog = self.ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        self.prog_lit = self.ctx.program(vertex_shader=_LIT_VERTEX_SHADER, fragment_shader=_LIT_FRAGMENT_SHADER)
        self._color_rb = self.ctx.renderbuffer((W, H), components=4, dtype="f1")
        self._depth_rb = self.ctx.renderbuffer((W, H), components=1, dtype="f4")
        self._zbuf = self.ctx.depth_renderbuffer((W, H))
        self.fbo = self.ctx.framebuffer(color_attachments=[self._color_rb, self._depth_rb],
                                        depth_attachment=self._zbuf)
        # Flip y in the projection so glReadPixels' first row is the image's top row: no copy.
        proj = np.diag([1.0, -1.0, 1.0, 1.0]) @ gl_projection(intrinsics)
        for prog in (self.prog, self.prog_lit):
            prog["u_proj"].write(proj.T.astype("f4").tobytes())  # GLSL matrices are column-major
        self._rgba = np.empty((H, W, 4), np.uint8)
        self._depth = np.empty((H, W), np.float32)
        self._static_vao = None
        self._static_bufs: list = []
        self._dyn_vao = None
        self._dyn_bufs: list = []
        self._dyn_pos = None
        self._dyn_nverts = 0
        self._bg = tuple(c / 255.0 for c in BACKGROUND_RGB)

    def _vao(self, positions, colors, faces, normals=None):
        """A vertex array on the flat program, or on the lit one when ``normals`` are given."""
        pos = self.ctx.buffer(np.ascontiguousarray(positions, dtype="f4").tobytes())
        col = self.ctx.buffer(np.ascontiguousarray(colors, dtype="u1").tobytes())
        idx = self.ctx.buffer(np.ascontiguousarray(faces, dtype="i4").tobytes())
        if normals is None:
            vao = self.ctx.vertex_array(self.prog, [(pos, "3f", "in_pos"), (col, "3f1", "in_color")],
                                        index_buffer=idx, index_element_size=4)
            return vao, [pos, col, idx]
        nrm = self.ctx.buffer(np.ascontiguousarray(normals, dtype="f4").tobytes())
        vao = self.ctx.vertex_array(self.prog_lit, [(pos, "3f", "in_pos"), (nrm, "3f", "in_normal"),
                                                    (col, "3f1", "in_color")],
                                    index_buffer=idx, index_element_size=4)
        return vao, [pos, col, idx, nrm]

    @staticmethod
    def _release(vao, bufs):
        if vao is not None:
            vao.release()
        for b in bufs:
            b.release()

    def set_static(self, mesh: MeshData) -> None:
        self._release(self._static_vao, self._static_bufs)
        self._static_vao, self._static_bufs = None, []
        if len(mesh.faces):
            tri = mesh.vertices[mesh.faces].astype(np.float64)  # (F, 3, 3): unshare per face
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
            self._static_vao, self._static_bufs = self._vao(
                tri.reshape(-1, 3), mesh.colors[mesh.faces].reshape(-1, 3),
                np.arange(3 * len(mesh.faces)).reshape(-1, 3), normals=np.repeat(n, 3, axis=0))

    def set_dynamic(self, faces: np.ndarray, colors: np.ndarray) -> None:
        self._release(self._dyn_vao, self._dyn_bufs)
        self._dyn_vao, self._dyn_bufs = None, []
        self._dyn_nverts = len(colors)
        if len(faces):
            self._dyn_vao, self._dyn_bufs = self._vao(np.zeros((len(colors), 3), "f4"), colors, faces)
            self._dyn_pos = self._dyn_bufs[0]

    def render(self, T_world_camera: np.ndarray, dynamic_vertices: np.ndarray | None = None) -> RGBDFrame:
        mgl = self._moderngl
        view = view_matrix(T_world_camera).T.astype("f4").tobytes()
        self.fbo.use()
        self.ctx.enable(mgl.DEPTH_TEST)
        self.ctx.disable(mgl.CULL_FACE)
        self.fbo.clear(*self._bg, 1.0, depth=1.0)
        # The depth attachment must read 0 where nothing is hit; clear() sets every attachment
        # to the same colour, so clear attachment 1 separately.
        self._depth_rb_clear()
        # the body first: it is nearest, so the depth test rejects the scene behind it early
        if dynamic_vertices is not None and self._dyn_vao is not None:
            v = np.ascontiguousarray(dynamic_vertices, dtype="f4")
            if v.shape != (self._dyn_nverts, 3):
                raise ValueError(f"dynamic vertices must be ({self._dyn_nverts}, 3), got {v.shape}")
            self.prog["u_view"].write(view)
            self._dyn_pos.write(v)
            self._dyn_vao.render(mgl.TRIANGLES)
        if self._static_vao is not None:
            self.prog_lit["u_view"].write(view)
            self._static_vao.render(mgl.TRIANGLES)
        self.fbo.read_into(self._rgba, components=4, attachment=0, dtype="f1")
        self.fbo.read_into(self._depth, components=1, attachment=1, dtype="f4")
        return RGBDFrame(self._rgba[..., :3], self._depth)

    def _depth_rb_clear(self) -> None:
        # glClearBufferfv on draw buffer 1 through moderngl's per-attachment clear
        self.fbo.color_mask = [(False, False, False, False), (True, False, False, False)]
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.fbo.color_mask = [(True, True, True, True), (True, True, True, True)]

    def close(self) -> None:
        if getattr(self, "ctx", None) is None:
            return
        self._release(self._static_vao, self._static_bufs)
        self._release(self._dyn_vao, self._dyn_bufs)
        self._static_vao = self._dyn_vao = None
        self._static_bufs, self._dyn_bufs = [], []
        self.fbo.release()
        for rb in (self._color_rb, self._depth_rb, self._zbuf):
            rb.release()
        self.prog.release()
        self.prog_lit.release()
        if self._own_ctx:
            self.ctx.release()
        self.ctx = None
