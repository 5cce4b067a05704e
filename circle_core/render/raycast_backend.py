"""The no-GL fallback: one embree ray per pixel centre (embreex), exact depth, same shading.

Used when no OpenGL context can be made, and as the ground truth the GL backends are tested
against. Rays start on the near plane (so near clipping matches rasterisation) with direction
``(x, y, -1)`` in the camera frame, so the hit distance plus ``near`` is the z-depth. A small
scene is rebuilt together with the body into one embree scene every frame (one ray pass); a
large one keeps its own BVH and the body is cast separately, only through the pixels of its
projected bounding box. embreex is used directly rather than through ``trimesh.ray``, which
builds one embree scene per mesh object and returns no barycentrics for the colour.

Speed: embreex cannot update a mesh's vertices in place, so the body is handed to embree anew
each frame; for anny (18k triangles) that costs ~25 ms CPU (mesh copy + BVH build, measured
here), which bounds this backend at roughly 10-20 frames/s. It is the fallback, not the workhorse."""

from __future__ import annotations

import numpy as np

from circle_core.errors import DependencyError
from circle_core.render.base import (AMBIENT, BACKGROUND_RGB, DIFFUSE, MeshData, RenderBackend,
                                     RGBDFrame, shade)
from circle_core.render.camera import CameraIntrinsics, pixel_rays, project_points


def _embree():
    try:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh
    except ImportError as e:  # pragma: no cover - embreex is a pinned dependency
        raise DependencyError(f"embreex is not installed ({e}): pip install embreex") from e
    return rtcore_scene, TriangleMesh


# Up to this many static faces, the scene is rebuilt with the body every frame (one ray pass);
# above it, its BVH is kept and the body is cast separately (two passes).
_MERGE_STATIC_FACES = 50_000


class _Hits:
    """Nearest hits of a ray batch: distance from the ray origin, triangle, barycentrics, normal."""

    def __init__(self, n: int):
        self.t = np.full(n, np.inf, np.float32)
        self.prim = np.full(n, -1, np.int32)
        self.u = np.zeros(n, np.float32)
        self.v = np.zeros(n, np.float32)
        self.ng = np.zeros((n, 3), np.float32)
        self.geom = np.full(n, -1, np.int8)  # 0 static, 1 dynamic


class RaycastBackend(RenderBackend):
    """embree ray casting renderer (CPU, no GL). See the module docstring."""

    name = "raycast"

    def __init__(self, intrinsics: CameraIntrinsics):
        super().__init__(intrinsics)
        self._rtcore_scene, self._TriangleMesh = _embree()
        self._rays_cam = pixel_rays(intrinsics).reshape(-1, 3).astype(np.float32)  # (H*W, 3), z = -1
        self._static: MeshData | None = None
        self._static_scene = None
        self._dyn_faces = np.zeros((0, 3), np.int32)
        self._dyn_colors = np.zeros((0, 3), np.uint8)

    def set_static(self, mesh: MeshData) -> None:
        self._static = mesh
        self._static_scene = self._build(mesh.vertices, mesh.faces) if len(mesh.faces) else None

    def set_dynamic(self, faces: np.ndarray, colors: np.ndarray) -> None:
        self._dyn_faces = np.ascontiguousarray(faces, dtype=np.int32)
        self._dyn_colors = np.ascontiguousarray(colors, dtype=np.uint8)

    def _build(self, vertices: np.ndarray, faces: np.ndarray):
        scene = self._rtcore_scene.EmbreeScene()
        self._TriangleMesh(scene, np.ascontiguousarray(vertices, dtype=np.float32),
                           np.ascontiguousarray(faces, dtype=np.int32))
        return scene

    @staticmethod
    def _cast(scene, origins, dirs, hits: _Hits, sel, geom_id: int | None) -> None:
        """Cast rays against ``scene``; keep the hits nearer than those in ``hits``.

        ``sel``: the pixel index of each ray, or None when the rays are all pixels in order.
        ``geom_id``: 0 static, 1 dynamic, None: embree's geometry id (0 static, 1 dynamic).
        """
        if scene is None or len(origins) == 0:
            return
        res = scene.run(origins, dirs, output=1)
        prim, t = res["primID"], res["tfar"]
        better = np.flatnonzero((prim >= 0) & (t < (hits.t if sel is None else hits.t[sel])))
        dst = better if sel is None else sel[better]
        hits.t[dst] = t[better]
        hits.prim[dst] = prim[better]
        hits.u[dst] = res["u"][better]
        hits.v[dst] = res["v"][better]
        hits.ng[dst] = res["Ng"][better]
        hits.geom[dst] = res["geomID"][better] if geom_id is None else geom_id

    def _body_rays(self, T_world_camera: np.ndarray, vertices: np.ndarray) -> np.ndarray | None:
        """Pixel indices inside the body's projected bounding box, or None for all pixels."""
        intr = self.intrinsics
        uv, depth = project_points(vertices, T_world_camera, intr)
        if not np.all(depth > intr.near_m):  # partly behind the near plane: bbox is not valid
            return None
        u0 = max(int(np.floor(uv[:, 0].min())), 0)
        u1 = min(int(np.ceil(uv[:, 0].max())), intr.width - 1)
        v0 = max(int(np.floor(uv[:, 1].min())), 0)
        v1 = min(int(np.ceil(uv[:, 1].max())), intr.height - 1)
        if u0 > u1 or v0 > v1:
            return np.zeros(0, np.int64)
        cols = np.arange(u0, u1 + 1)
        rows = np.arange(v0, v1 + 1)
        return (rows[:, None] * intr.width + cols[None, :]).ravel()

    def _trace(self, T: np.ndarray, dynamic_vertices: np.ndarray | None, rays_cam: np.ndarray,
               body_sel: bool) -> tuple[_Hits, np.ndarray, np.ndarray, np.ndarray]:
        """Trace camera-frame rays (z = -1 scaled) from the near plane; returns hits, dirs, depth, valid."""
        intr = self.intrinsics
        R = T[:3, :3].astype(np.float32)
        rc = rays_cam
        # R @ d per ray, spelled out: BLAS on an (N, 3) x (3, 3) product is slower than this
        dirs = rc[:, 0:1] * R[:, 0] + rc[:, 1:2] * R[:, 1] + rc[:, 2:3] * R[:, 2]
        origins = T[:3, 3].astype(np.float32) + dirs * np.float32(intr.near_m)
        hits = _Hits(len(dirs))
        dyn_v = None
        if dynamic_vertices is not None and len(self._dyn_faces):
            dyn_v = np.ascontiguousarray(dynamic_vertices, dtype=np.float32)
            if dyn_v.shape != (len(self._dyn_colors), 3):
                raise ValueError(f"dynamic vertices must be ({len(self._dyn_colors)}, 3), got {dyn_v.shape}")
        n_static = 0 if self._static is None else len(self._static.faces)
        if dyn_v is not None and n_static <= _MERGE_STATIC_FACES:
            # small scene: one embree scene with both meshes, rebuilt per frame, one ray pass
            scene = self._rtcore_scene.EmbreeScene()
            if n_static:
                self._TriangleMesh(scene, self._static.vertices, self._static.faces)  # geomID 0
            self._TriangleMesh(scene, dyn_v, self._dyn_faces)  # geomID 1 (0 without a scene)
            self._cast(scene, origins, dirs, hits, None, None if n_static else 1)
            return self._finish(hits, dirs)
        self._cast(self._static_scene, origins, dirs, hits, None, 0)
        if dyn_v is not None:
            # large scene: keep its BVH, cast the body separately, inside its projected box
            sel = self._body_rays(T, dyn_v) if body_sel else None
            scene = self._build(dyn_v, self._dyn_faces)
            if sel is None:
                self._cast(scene, origins, dirs, hits, None, 1)
            elif len(sel):
                self._cast(scene, origins[sel], dirs[sel], hits, sel, 1)
        return self._finish(hits, dirs)

    def _finish(self, hits: _Hits, dirs: np.ndarray):
        intr = self.intrinsics
        depth = hits.t + np.float32(intr.near_m)
        valid = (hits.prim >= 0) & (depth <= intr.far_m)
        depth[~valid] = 0.0
        return hits, dirs, depth, valid

    def depth_at(self, T_world_camera: np.ndarray, dynamic_vertices: np.ndarray | None,
                 uv: np.ndarray) -> np.ndarray:
        """z-depth (P,) metres (0 = no surface) through arbitrary image points ``uv`` (P, 2).

        ``uv`` in OpenCV pixel coordinates (column, row; centres at integers), sub-pixel allowed:
        the ground truth at exactly the points a rasteriser sampled.
        """
        intr = self.intrinsics
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        rays = np.stack([(uv[:, 0] - intr.cx) / intr.fx, -(uv[:, 1] - intr.cy) / intr.fy,
                         -np.ones(len(uv))], axis=1).astype(np.float32)
        return self._trace(np.asarray(T_world_camera, dtype=np.float64), dynamic_vertices, rays, False)[2]

    def render(self, T_world_camera: np.ndarray, dynamic_vertices: np.ndarray | None = None) -> RGBDFrame:
        intr = self.intrinsics
        hits, dirs, depth, valid = self._trace(np.asarray(T_world_camera, dtype=np.float64),
                                               dynamic_vertices, self._rays_cam, True)
        n = len(dirs)
        rgb = np.empty((n, 3), np.uint8)
        rgb[:] = BACKGROUND_RGB
        eye = np.asarray(T_world_camera, dtype=np.float64)[:3, 3].astype(np.float32)
        for geom, mesh_faces, colors, verts in self._shading_sources(dynamic_vertices):
            sel = np.flatnonzero(valid & (hits.geom == geom))
            if not len(sel):
                continue
            tri = mesh_faces[hits.prim[sel]]  # (M, 3) vertex ids
            u, v = hits.u[sel], hits.v[sel]
            w = np.stack([1 - u - v, u, v], axis=1)  # (M, 3) barycentric weights of the vertices
            ng = hits.ng[sel]
            ng = ng / np.sqrt(np.einsum("mk,mk->m", ng, ng) + 1e-30)[:, None]
            albedo = colors[tri].astype(np.float32)  # (M, 3 vertices, 3 channels)
            if geom == 0:
                # as the GL backends light the scene: per vertex (face normal, direction to the
                # eye at that vertex), interpolated across the face
                to_eye = eye - verts[tri]  # (M, 3, 3)
                cos = np.einsum("mk,mjk->mj", ng, to_eye) / np.sqrt(np.einsum("mjk,mjk->mj", to_eye, to_eye) + 1e-30)
                col = np.einsum("mj,mjc->mc", w * (AMBIENT + DIFFUSE * np.abs(cos)), albedo)
                rgb[sel] = np.clip(col + 0.5, 0, 255).astype(np.uint8)
            else:  # the body: flat, per pixel
                d = dirs[sel]
                cos = np.einsum("mk,mk->m", ng, d) / np.sqrt(np.einsum("mk,mk->m", d, d) + 1e-30)
                rgb[sel] = shade(np.einsum("mj,mjc->mc", w, albedo), cos)
        return RGBDFrame(rgb.reshape(intr.height, intr.width, 3), depth.reshape(intr.height, intr.width))

    def _shading_sources(self, dynamic_vertices):
        """(geometry id, faces, vertex colours, vertices) of the static and the dynamic mesh."""
        if self._static is not None:
            yield 0, self._static.faces, self._static.colors, self._static.vertices
        yield 1, self._dyn_faces, self._dyn_colors, dynamic_vertices
