"""Latent markers: where each marker sits on a subject's body, how it moves, and its Jacobian.

A latent marker is a point ``p`` in the rest pose (metres, Y up) near its layout vertex ``v``:
``p = rest_vertex(v, shape) + d``, with ``d`` the offset from the skin (initially the vertex normal
times the layout's 9.5 mm; stage I refines it). It moves with the skin exactly as its vertex
does - skinned with the vertex's linear-blend-skinning weights ``w`` - so ``d`` is expressed in
the local frame of the surface::

    q_k = G_k (p - J_k) + P_k          # the point carried rigidly by joint k      (B, M, 22, 3)
    m   = sum_k w_k q_k + trans        # the posed marker                          (B, M, 3)

with ``G`` (B, 22, 3, 3) global joint rotations, ``P`` (B, 22, 3) posed joints before ``trans``
and ``J`` (22, 3) rest joints (``circle_core.body.base`` semantics). With ``d = 0`` this is the body
model's own vertex.

Jacobian (analytic; much cheaper than forward-mode autodiff over 69 parameters). A pose update
that turns joint j's subtree about ``P_j`` by ``exp([omega_j]x)`` in the world (equivalently
``R_j <- R_j exp([delta_j]x)`` with ``delta_j = G_j^T omega_j``) moves a point carried by a joint
k below j by ``-[q_k - P_j]x omega_j``, so::

    dm/domega_j = -[A_j - s_j P_j]x,   A_j = sum_{k in sub(j)} w_k q_k,  s_j = sum_{k in sub(j)} w_k
    dm/dtrans   = I

``sub(j)`` is j and its descendants (``subtree_matrix``).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from circle_core.errors import DependencyError
from circle_core.skeleton import SMPLX_PARENTS

NUM_JOINTS = len(SMPLX_PARENTS)
NUM_POSE_PARAMS = 3 * NUM_JOINTS + 3  # 22 joint increments + translation = 69


def subtree_matrix(parents=SMPLX_PARENTS) -> np.ndarray:
    """(J, J) float: ``D[j, k] = 1`` when joint k is j or one of its descendants."""
    n = len(parents)
    d = np.eye(n)
    for k in range(n):
        j = parents[k]
        while j >= 0:
            d[j, k] = 1.0
            j = parents[j]
    return d


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals (trimesh), pointing out of the body.

    Args:
        vertices: (V, 3) metres.
        faces: (F, 3) counter-clockwise seen from outside.
    """
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces),
                           process=False)
    return np.asarray(mesh.vertex_normals, dtype=np.float64)


def body_skin_weights(body, vertex_ids) -> Tensor:
    """(K, 22) skinning weights of ``vertex_ids`` (model dtype / device).

    Needs the backend's ``skin_weights`` (V, 22) buffer (anny has it): latent markers are skinned
    with their vertex's weights, as the studio skins its markers.
    """
    weights = getattr(body, "skin_weights", None)
    if weights is None:
        raise DependencyError(f"body model {getattr(body, 'name', body)!r} exposes no "
                              f"skin_weights (V, 22); the marker fitter needs them")
    ids = torch.as_tensor(np.asarray(vertex_ids), device=weights.device, dtype=torch.long)
    return weights[ids]


def skin_markers(rest_positions: Tensor, skin_weights: Tensor, rest_joints: Tensor,
                 global_rotmats: Tensor, posed_joints: Tensor, trans: Tensor
                 ) -> tuple[Tensor, Tensor]:
    """Pose latent markers (module docstring).

    Args:
        rest_positions: (M, 3) metres, rest pose, or (B, M, 3).
        skin_weights: (M, 22), rows summing to 1.
        rest_joints: (22, 3) metres, rest pose (or (B, 22, 3)).
        global_rotmats: (B, 22, 3, 3) global joint rotations.
        posed_joints: (B, 22, 3) metres, posed joints before ``trans``.
        trans: (B, 3) metres.
    Returns:
        markers (B, M, 3) metres, world; carried points q (B, M, 22, 3) (for the Jacobian).
    """
    # q[b, m, k] = G[b, k] @ (p[m] - J[k]) + P[b, k]                          # (B, M, 22, 3)
    local = rest_positions[..., :, None, :] - rest_joints[..., None, :, :]   # (.., M, 22, 3)
    if local.dim() == 3:
        q = torch.einsum("bkij,mkj->bmki", global_rotmats, local)
    else:
        q = torch.einsum("bkij,bmkj->bmki", global_rotmats, local)
    q = q + posed_joints[:, None]
    # m = sum_k w[m, k] q[b, m, k] + trans                                     # (B, M, 3)
    markers = torch.einsum("mk,bmki->bmi", skin_weights, q) + trans[:, None]
    return markers, q


class MarkerSkinning:
    """:func:`skin_markers` for fixed latent markers, over each marker's non-zero weights only.

    A marker's vertex is bound to at most a handful of the 22 joints (anny: <= 5), so carrying it
    by those alone is exact and ~5x cheaper than by all 22.

    Args:
        rest_positions: (M, 3) metres, rest pose.
        skin_weights: (M, 22).
        rest_joints: (22, 3) metres.
    """

    def __init__(self, rest_positions: Tensor, skin_weights: Tensor, rest_joints: Tensor):
        nonzero = skin_weights > 0
        k = max(1, int(nonzero.sum(dim=1).max()))
        weights, joint = torch.topk(skin_weights, k, dim=1)                  # (M, K)
        self.joint = joint                                                   # (M, K) int64
        self.weights = torch.where(weights > 0, weights, torch.zeros_like(weights))
        self.local = rest_positions[:, None, :] - rest_joints[joint]         # (M, K, 3)

    def __call__(self, global_rotmats: Tensor, posed_joints: Tensor, trans: Tensor
                 ) -> tuple[Tensor, Tensor]:
        """
        Args:
            global_rotmats: (B, 22, 3, 3); posed_joints: (B, 22, 3) before trans; trans (B, 3).
        Returns:
            markers (B, M, 3) metres; carried points q (B, M, K, 3) by each marker's K joints.
        """
        g = global_rotmats[:, self.joint]                                    # (B, M, K, 3, 3)
        q = (g @ self.local[None, ..., None])[..., 0] + posed_joints[:, self.joint]
        markers = (self.weights[None, ..., None] * q).sum(dim=2) + trans[:, None]
        return markers, q


class MarkerJacobian:
    """Analytic Jacobian of posed latent markers and the Gauss-Newton normal equations.

    Parameters are world-frame increments: ``omega_j`` turns joint j's subtree about ``P_j`` by
    ``exp([omega_j]x)`` in the world (``omega_0`` the whole body about the pelvis), then the
    translation. The local increment is ``delta_j = G_j^T omega_j``
    (``G_j exp(delta_j) = exp(omega_j) G_j``), and ``dm/domega_j = -[v_j]x`` with
    ``v_j = A_j - s_j P_j`` (module docstring) - no rotation in it, which makes the normal
    equations closed-form in ``v`` (``[a]x^T [b]x = (a.b) I - b a^T``) and 3x cheaper than
    forming J (B, 3M, 69) and J^T W J.

    Args:
        skinning: the markers' :class:`MarkerSkinning` (its K joints per marker).
    """

    def __init__(self, skinning: MarkerSkinning, parents=SMPLX_PARENTS):
        w = skinning.weights
        d = torch.as_tensor(subtree_matrix(parents), dtype=w.dtype, device=w.device)  # (22, 22)
        # dw[m, j, k] = D[j, joint[m, k]] w[m, k]: weight of the k-th carried point in j's sum
        self.dw = d[:, skinning.joint].permute(1, 0, 2) * w[:, None, :]     # (M, 22, K)
        self.s = self.dw.sum(dim=2)                                          # (M, 22)
        # block sparsity of H: joints j, k couple when some marker moves with both (v_j, v_k
        # non-zero); the translation couples with everything
        moves = (self.s > 0).cpu().numpy()                                   # (M, 22)
        pattern = np.eye(NUM_JOINTS + 1, dtype=bool)
        pattern[:NUM_JOINTS, :NUM_JOINTS] |= (moves.T.astype(int) @ moves.astype(int)) > 0
        pattern[NUM_JOINTS, :] = pattern[:, NUM_JOINTS] = True
        self.block_pattern = pattern                                         # (23, 23)

    def lever_arms(self, q: Tensor, posed_joints: Tensor) -> Tensor:
        """(B, M, 22, 3) ``v[m, j] = A_j - s_j P_j`` (zero where the marker is not below j).

        Args:
            q: (B, M, K, 3) carried points from :class:`MarkerSkinning`.
            posed_joints: (B, 22, 3) metres, before trans.
        """
        # A[b, m, j] = sum_k dw[m, j, k] q[b, m, k]                            # (B, M, 22, 3)
        a = torch.einsum("mjk,bmkc->bmjc", self.dw, q)
        return a - self.s[None, :, :, None] * posed_joints[:, None]

    def jacobian(self, q: Tensor, posed_joints: Tensor) -> Tensor:
        """(B, M, 3, 69) d marker / d (omega_0..omega_21, trans): the explicit form (tests)."""
        v = self.lever_arms(q, posed_joints)
        batch, n_markers = q.shape[:2]
        jac = -skew(v).permute(0, 1, 3, 2, 4).reshape(batch, n_markers, 3, 3 * NUM_JOINTS)
        eye = torch.eye(3, dtype=q.dtype, device=q.device).expand(batch, n_markers, 3, 3)
        return torch.cat([jac, eye], dim=-1)

    def normal_equations(self, q: Tensor, posed_joints: Tensor, residual: Tensor,
                         weight: Tensor) -> tuple[Tensor, Tensor]:
        """``H = J^T W J`` and ``g = J^T W e`` without forming J, batch LAST.

        Batch-last because :func:`tree_solve` works on vectors over frames, and building H in
        that layout saves copies of the (B, 69, 69) array.

        Args:
            q: (B, M, K, 3) carried points.
            posed_joints: (B, 22, 3) metres, before trans.
            residual: (B, M, 3) fitted minus observed marker, metres.
            weight: (B, M) per-marker weight (IRLS x visibility x marker weight).
        Returns:
            H (69, 69, B), g (69, B), in (omega, trans) coordinates.
        """
        batch, n_markers = q.shape[:2]
        nr = 3 * NUM_JOINTS
        v = self.lever_arms(q, posed_joints).reshape(batch, n_markers, nr)
        vw = v * weight[..., None]
        h = q.new_empty(NUM_POSE_PARAMS, NUM_POSE_PARAMS, batch)
        # S[(j, c), (k, d)] = sum_m w v[m, j, c] v[m, k, d]                   # (66, 66, B)
        s5 = torch.einsum("bmi,bmj->ijb", vw, v).reshape(NUM_JOINTS, 3, NUM_JOINTS, 3, batch)
        # H_jk = sum [v_j]x^T [v_k]x = tr(S_jk) I - S_jk^T
        h_rr = h[:nr, :nr].view(NUM_JOINTS, 3, NUM_JOINTS, 3, batch)
        torch.neg(s5.transpose(1, 3), out=h_rr)
        trace = s5.diagonal(dim1=1, dim2=3).sum(-1)                           # (22, 22, B)
        for a in range(3):
            h_rr[:, a, :, a] += trace
        # H_jt = (-[v_j]x)^T I = [sum_m w v_j]x ;  H_tt = sum_m w I
        sum_v = vw.sum(dim=1).reshape(batch, NUM_JOINTS, 3)
        h_rt = skew(sum_v).permute(1, 2, 3, 0).reshape(nr, 3, batch)          # rows (j, a)
        h[:nr, nr:] = h_rt
        h[nr:, :nr] = h_rt.transpose(0, 1)
        h[nr:, nr:] = 0.0
        total = weight.sum(dim=1)
        for a in range(3):
            h[nr + a, nr + a] = total
        # g_j = sum_m w v_j x e ;  g_t = sum_m w e
        t = torch.einsum("bmi,bmd->idb", vw, residual).reshape(NUM_JOINTS, 3, 3, batch)
        g = q.new_empty(NUM_POSE_PARAMS, batch)
        g_r = g[:nr].view(NUM_JOINTS, 3, batch)
        g_r[:, 0] = t[:, 1, 2] - t[:, 2, 1]
        g_r[:, 1] = t[:, 2, 0] - t[:, 0, 2]
        g_r[:, 2] = t[:, 0, 1] - t[:, 1, 0]
        g[nr:] = (weight[..., None] * residual).sum(dim=1).t()
        return h, g


def tree_solve(h: Tensor, g: Tensor, pattern: np.ndarray | None = None,
               parents=SMPLX_PARENTS) -> tuple[Tensor, Tensor]:
    """Solve ``H x = g`` for the fitter's normal equations by block-sparse Cholesky.

    Written here because batched LAPACK is slow for many small systems (torch's batched
    Cholesky of 1200 69x69 matrices: ~140 ms on one core, a per-matrix loop). H has 3x3 blocks
    (22 joints + the translation) and is sparse: joint blocks couple only when some marker moves
    with both (``MarkerJacobian.block_pattern``). Joints are eliminated leaves first (children
    before parents), then the translation; a symbolic pass over the pattern lists each step's
    neighbours including fill-in (little: mostly ancestors, which are coupled already). Blocks are
    factored in closed form and the batch is kept last, so every operation is a vector operation
    over frames.

    Args:
        h: (69, 69, B) symmetric positive definite, batch LAST; overwritten (it holds the Schur
            complements afterwards).
        g: (69, B) right-hand side.
        pattern: (23, 23) bool block sparsity (symmetric, with the diagonal); default: every
            joint coupled with its ancestors and the translation with all.
    Returns:
        x (B, 69) and ok (B,) bool (False where a pivot was not positive: x is then zero).
    """
    n_joints = len(parents)
    if pattern is None:
        pattern = np.eye(n_joints + 1, dtype=bool)
        for k in range(n_joints):
            j = parents[k]
            while j >= 0:
                pattern[j, k] = pattern[k, j] = True
                j = parents[j]
        pattern[n_joints, :] = pattern[:, n_joints] = True
    a = h                                                                    # (69, 69, B)
    r = g.clone()                                                            # (69, B)
    ok = torch.ones(h.shape[-1], dtype=torch.bool, device=h.device)
    steps = _elimination_steps(np.asarray(pattern, dtype=bool), h.device)
    inv = {}
    lower = {}
    for j, nb in steps:
        jj = slice(3 * j, 3 * j + 3)
        l_inv, good = _chol3_inverse(a[jj, jj])
        ok &= good
        inv[j] = l_inv                                                       # L_jj^-1 (3, 3, B)
        if nb is None:
            continue
        # L_Nj = H_Nj L_jj^-T ; H_NN -= L_Nj L_Nj^T
        l_nj = torch.einsum("ikb,jkb->ijb", a[nb, jj], l_inv)                 # (3n, 3, B)
        lower[j] = l_nj
        a[nb[:, None], nb[None, :]] -= torch.einsum("ikb,jkb->ijb", l_nj, l_nj)
    # forward: L y = g (elimination order), back: L^T x = y (reverse order)
    y = torch.zeros_like(r)
    for j, nb in steps:
        jj = slice(3 * j, 3 * j + 3)
        y[jj] = torch.einsum("ikb,kb->ib", inv[j], r[jj])
        if nb is not None:
            r[nb] -= torch.einsum("ikb,kb->ib", lower[j], y[jj])
    x = torch.zeros_like(r)
    for j, nb in reversed(steps):
        jj = slice(3 * j, 3 * j + 3)
        rhs = y[jj]
        if nb is not None:
            rhs = rhs - torch.einsum("kib,kb->ib", lower[j], x[nb])
        x[jj] = torch.einsum("kib,kb->ib", inv[j], rhs)
    x = torch.where(ok[None], x, torch.zeros_like(x)).t()
    return x, ok


_STEPS_CACHE: dict = {}


def _elimination_steps(pattern: np.ndarray, device) -> list:
    """Elimination order (joints from the last index down - children before parents - then the
    translation) with each step's not-yet-eliminated neighbours after fill-in (scalar indices)."""
    key = (pattern.tobytes(), pattern.shape, str(device))
    if key not in _STEPS_CACHE:
        n = pattern.shape[0]
        adj = pattern.copy()
        order = list(range(n - 2, -1, -1)) + [n - 1]
        done = np.zeros(n, dtype=bool)
        steps = []
        for j in order:
            done[j] = True
            nb = [k for k in order if not done[k] and adj[j, k]]
            for a_ in nb:                       # fill-in: the neighbours become coupled
                adj[a_, nb] = True
            idx = [3 * k + c for k in nb for c in range(3)]
            steps.append((j, torch.as_tensor(idx, device=device) if idx else None))
        _STEPS_CACHE[key] = steps
    return _STEPS_CACHE[key]


def _chol3_inverse(a: Tensor) -> tuple[Tensor, Tensor]:
    """Inverse of the Cholesky factor of (3, 3, B) SPD blocks, closed form; and ok (B,)."""
    d0 = a[0, 0]
    ok = d0 > 0
    l00 = torch.sqrt(d0.clamp(min=1e-30))
    l10, l20 = a[1, 0] / l00, a[2, 0] / l00
    d1 = a[1, 1] - l10 * l10
    ok &= d1 > 0
    l11 = torch.sqrt(d1.clamp(min=1e-30))
    l21 = (a[2, 1] - l20 * l10) / l11
    d2 = a[2, 2] - l20 * l20 - l21 * l21
    ok &= d2 > 0
    l22 = torch.sqrt(d2.clamp(min=1e-30))
    z = torch.zeros_like(l00)
    i00, i11, i22 = 1 / l00, 1 / l11, 1 / l22
    i10 = -l10 * i00 * i11
    i21 = -l21 * i11 * i22
    i20 = (l10 * l21 - l11 * l20) * i00 * i11 * i22
    return torch.stack([torch.stack([i00, z, z]), torch.stack([i10, i11, z]),
                        torch.stack([i20, i21, i22])]), ok


def skew(v: Tensor) -> Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrices ``[v]x``."""
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v.unbind(-1)
    return torch.stack([torch.stack([zero, -z, y], -1),
                        torch.stack([z, zero, -x], -1),
                        torch.stack([-y, x, zero], -1)], -2)


__all__ = ["subtree_matrix", "vertex_normals", "body_skin_weights", "skin_markers",
           "MarkerSkinning", "MarkerJacobian", "tree_solve", "skew", "NUM_POSE_PARAMS",
           "NUM_JOINTS"]
