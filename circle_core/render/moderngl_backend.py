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

The static scene is cut into its connected pieces at upload. A piece that is a closed,
consistently oriented surface (every edge used once in each direction) bounds a solid, and from
a camera outside that solid the nearest hit along any ray *enters* it, through a face turned
towards the camera: the faces turned away can never be the nearest, so they are culled (exact, not
an approximation). "Outside" is decided per frame by the piece's bounding box grown by the
near-plane corner distance; a camera inside the box (the room shell seen from within, or a camera
inside a wall) draws that piece without culling. The pieces are drawn nearest box first, so the
depth test rejects more of the far ones before shading. On llvmpipe the scene's fill was most of
the frame's cost: the media room seen from the headset is ~4.1 surfaces deep per pixel, ~2.1 after
culling, of which ~1.2 pass the depth test (the rest are rejected, which costs less). The rule
takes a closed piece to be a solid's boundary; a closed piece that passes through itself with
parts turned inside out could lose a face it needs (built and scanned scenes do not do that).

On a CPU machine llvmpipe rasterises on ``LP_NUM_THREADS`` threads (default: all cores); where
several processes render at once (Dask workers) or the cores are busy, ``LP_NUM_THREADS=0``
(rasterise on the calling thread) was faster here.
"""

from __future__ import annotations

import numpy as np

from circle_core.errors import DependencyError
from circle_core.render.base import AMBIENT, BACKGROUND_RGB, DIFFUSE, MeshData, RenderBackend, RGBDFrame
from circle_core.render.camera import CameraIntrinsics, gl_projection, view_matrix

# A scene with more pieces than this is drawn in a fixed order (rewriting a large index buffer
# every frame to sort it costs more than the early depth rejections it buys).
_MAX_SORTED_PIECES = 256


def closed_pieces(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a mesh into connected pieces and say which bound a solid, and which way they face.

    Pieces are faces connected through shared edges of vertex *indices* (objects concatenated into
    one mesh stay apart even where they touch). Within a piece, vertices at identical positions are welded
    before the check (a split colour seam does not open a surface). A piece is *closed* when each
    of its directed edges ``a->b`` occurs exactly once and so does ``b->a``: a consistently
    oriented surface without boundary. A mesh whose seams split it into index-disconnected
    patches gives open pieces, which are simply never culled.

    Args:
        vertices: (V, 3) float positions (any unit).
        faces: (F, 3) int vertex indices.
    Returns:
        piece: (F,) int piece id of each face, 0..P-1.
        orientation: (P,) int8: +1 closed with outward normals (positive signed volume), -1 closed
            with inward normals, 0 open, degenerate or of zero volume (never culled).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    faces = np.asarray(faces, np.int64)
    F, V = len(faces), len(vertices)
    if F == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int8)
    a0 = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])  # directed edges: rows k, F+k, 2F+k
    b0 = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    # faces are connected through shared edges (a shared vertex alone does not join two surfaces,
    # which might face opposite ways)
    e = np.minimum(a0, b0) * V + np.maximum(a0, b0)
    by_e = np.argsort(e, kind="stable")
    same = e[by_e][1:] == e[by_e][:-1]
    face_of = by_e % F
    graph = coo_matrix((np.ones(int(same.sum()), np.int8), (face_of[:-1][same], face_of[1:][same])),
                       shape=(F, F))
    n_pieces, piece = connected_components(graph, directed=False)
    # each vertex takes the piece of a face using it (for the weld below; a vertex shared by
    # two pieces is welded within one of them, which only ever makes a piece look open)
    vlabel = np.full(V, -1, np.int64)
    vlabel[faces.reshape(-1)] = np.repeat(piece, 3)
    # weld within each piece: (piece, x, y, z) rows, so pieces touching each other stay apart
    # (sorts rather than np.unique/np.isin: several times faster on 100k-face scans)
    rows = np.column_stack([vlabel.astype(np.float64), np.asarray(vertices, np.float64)])
    by_row = np.lexsort(rows.T[::-1])
    srows = rows[by_row]
    weld = np.empty(V, np.int64)
    weld[by_row] = np.cumsum(np.r_[True, np.any(srows[1:] != srows[:-1], axis=1)]) - 1
    a, b = weld[a0], weld[b0]
    nv = int(weld.max()) + 1
    # closed and oriented: each undirected edge occurs exactly twice, once in each direction
    u = np.minimum(a, b) * nv + np.maximum(a, b)
    by_edge = np.argsort(u, kind="stable")
    us = u[by_edge]
    run = np.cumsum(np.r_[True, us[1:] != us[:-1]]) - 1
    run_ok = (np.bincount(run) == 2) & (np.bincount(run, weights=(a < b)[by_edge]) == 1)
    edge_ok = np.empty(len(u), bool)
    edge_ok[by_edge] = run_ok[run]
    edge_ok &= a != b
    face_ok = edge_ok.reshape(3, F).all(axis=0)
    bad = np.bincount(piece[~face_ok], minlength=n_pieces) > 0
    v = np.asarray(vertices, np.float64)[faces]  # (F, 3, 3)
    vol6 = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2]))  # 6 x signed tetra volumes
    vol = np.bincount(piece, weights=vol6, minlength=n_pieces)
    # zero-volume "solids" (flat, doubled sheets) have no inside: leave them two-sided
    scale = np.bincount(piece, weights=np.abs(vol6), minlength=n_pieces)
    orientation = np.where(bad | (np.abs(vol) <= 1e-9 * np.maximum(scale, 1e-30)), 0,
                           np.sign(vol)).astype(np.int8)
    return piece, orientation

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
        self._static_idx = None  # index buffer, rewritten when the draw order changes
        self._pieces = None  # per piece: first face, face count, box lo/hi, orientation
        self._draw_key = None  # the order and cull modes the index buffer holds
        self._draws: list[tuple[str | None, int, int]] = []  # (cull mode, first index, count)
        # A camera this far outside a piece's box has its whole near-plane rectangle outside it
        # (the rectangle's corners lie within near * |(x/z, y/z, 1)| of the eye).
        cx = max(abs(-0.5 - intrinsics.cx), abs(W - 0.5 - intrinsics.cx)) / intrinsics.fx
        cy = max(abs(-0.5 - intrinsics.cy), abs(H - 0.5 - intrinsics.cy)) / intrinsics.fy
        self._box_margin_m = 1.01 * intrinsics.near_m * float(np.sqrt(1.0 + cx * cx + cy * cy)) + 1e-6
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
        self._static_vao, self._static_bufs, self._static_idx = None, [], None
        self._pieces, self._draw_key, self._draws = None, None, []
        if len(mesh.faces):
            piece, orientation = closed_pieces(mesh.vertices, mesh.faces)
            by_piece = np.argsort(piece, kind="stable")  # faces grouped by piece
            faces = mesh.faces[by_piece]
            piece = piece[by_piece]
            tri = mesh.vertices[faces].astype(np.float64)  # (F, 3, 3): unshare per face
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
            self._static_vao, self._static_bufs = self._vao(
                tri.reshape(-1, 3), mesh.colors[faces].reshape(-1, 3),
                np.arange(3 * len(faces)).reshape(-1, 3), normals=np.repeat(n, 3, axis=0))
            self._static_idx = self._static_bufs[2]
            count = np.bincount(piece, minlength=len(orientation))
            first = np.concatenate([[0], np.cumsum(count)[:-1]])
            lo = np.full((len(count), 3), np.inf)
            hi = np.full((len(count), 3), -np.inf)
            np.minimum.at(lo, piece, tri.min(axis=1))
            np.maximum.at(hi, piece, tri.max(axis=1))
            self._pieces = (first, count, lo, hi, orientation)

    def _static_draws(self, eye: np.ndarray) -> list[tuple[str | None, int, int]]:
        """The static scene's draw calls for a camera at ``eye`` (3,) metres, world.

        Returns (cull mode or None, first index, index count) runs over the index buffer, which is
        rewritten here when the order changes: culled pieces nearest box first, then the pieces
        drawn two-sided (those whose box holds the camera), also nearest first.
        """
        first, count, lo, hi, orientation = self._pieces
        outside = np.any((eye < lo - self._box_margin_m) | (eye > hi + self._box_margin_m), axis=1)
        # +1: cull the faces turned away (outward solid), -1: the ones turned towards (inward)
        mode = np.where(outside, orientation, 0)
        dist = np.linalg.norm(np.maximum(np.maximum(lo - eye, eye - hi), 0.0), axis=1)
        if len(count) > _MAX_SORTED_PIECES:
            dist = np.zeros_like(dist)
        # groups in draw order: culled (either way round) before two-sided, nearest first within
        order = np.lexsort((dist, mode == 0))
        key = (order.tobytes(), mode[order].tobytes())
        if key != self._draw_key:
            idx = np.concatenate([np.arange(3 * first[k], 3 * (first[k] + count[k]), dtype=np.int32)
                                  for k in order])
            self._static_idx.write(idx)
            draws, start = [], 0
            for k in order:
                cull = {1: "back", -1: "front", 0: None}[int(mode[k])]
                n = 3 * int(count[k])
                if draws and draws[-1][0] == cull:
                    draws[-1] = (cull, draws[-1][1], draws[-1][2] + n)
                else:
                    draws.append((cull, start, n))
                start += n
            self._draw_key, self._draws = key, draws
        return self._draws

    def set_dynamic(self, faces: np.ndarray, colors: np.ndarray) -> None:
        self._release(self._dyn_vao, self._dyn_bufs)
        self._dyn_vao, self._dyn_bufs = None, []
        self._dyn_nverts = len(colors)
        if len(faces):
            # Faces in order of their lowest vertex index: Mesa's draw module re-shades a vertex
            # that falls out of its small per-batch cache, and this order keeps more of them in it
            # (anny: ~25 % fewer vertex-shader runs, ~10 % less time binning the body).
            faces = np.asarray(faces)
            faces = faces[np.argsort(faces.min(axis=1), kind="stable")]
            self._dyn_vao, self._dyn_bufs = self._vao(np.zeros((len(colors), 3), "f4"), colors, faces)
            self._dyn_pos = self._dyn_bufs[0]

    def render(self, T_world_camera: np.ndarray, dynamic_vertices: np.ndarray | None = None) -> RGBDFrame:
        mgl = self._moderngl
        view = view_matrix(T_world_camera).T.astype("f4").tobytes()
        self.fbo.use()
        self.ctx.enable(mgl.DEPTH_TEST)
        self.ctx.disable(mgl.CULL_FACE)
        # The y-flipped projection mirrors the image, so a face wound counter-clockwise seen from
        # its front lands clockwise on screen: call clockwise "front".
        self.ctx.front_face = "cw"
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
            for cull, first, count in self._static_draws(np.asarray(T_world_camera, np.float64)[:3, 3]):
                if cull is None:
                    self.ctx.disable(mgl.CULL_FACE)
                else:
                    self.ctx.enable(mgl.CULL_FACE)
                    self.ctx.cull_face = cull
                self._static_vao.render(mgl.TRIANGLES, vertices=count, first=first)
            self.ctx.disable(mgl.CULL_FACE)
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
        self._static_vao = self._dyn_vao = self._static_idx = None
        self._static_bufs, self._dyn_bufs = [], []
        self.fbo.release()
        for rb in (self._color_rb, self._depth_rb, self._zbuf):
            rb.release()
        self.prog.release()
        self.prog_lit.release()
        if self._own_ctx:
            self.ctx.release()
        self.ctx = None
