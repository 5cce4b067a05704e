"""BVH motion files: reader (hierarchy + bulk MOTION parse), vectorised forward kinematics, writer.

What the reader accepts: any Euler order per joint, any subset of the six channels on any joint
(Vicon Shogun puts 6 on every joint), tabs or spaces, CRLF, End Sites, ``Frame Time``. Rotations
are intrinsic in channel order (``Zrotation Xrotation Yrotation`` is ``Rz @ Rx @ Ry``).

FK semantics (the ones pybvh and Blender use): a joint's local translation is its position
channels where it has them (they replace the OFFSET, the root's included) and its OFFSET
otherwise; ``p_j = p_parent + G_parent @ t_j``, ``G_j = G_parent @ R_j``.

Units and up axis: BVH has neither, so they come from the arguments, else from the raw
session's ``session.json`` (``mocap.units`` / ``mocap.up_axis``, two folders up from
``raw/<session>/mocap/<clip>.bvh``), else the up axis defaults to Y (the BVH convention) and the
units are inferred from the skeleton's rest height — an error when no unit gives a human height.

Every malformed input raises :class:`BVHError` naming the file and the line.
"""

from __future__ import annotations

import json
import math
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from circle_core.atomic import write_text
from circle_core.errors import BVHError, ConfigError

CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_CHANNEL_LOOKUP = {c.lower(): c for c in CHANNEL_NAMES}

# Rest-pose height ranges (in each unit) that we accept as a human skeleton when inferring units.
HUMAN_HEIGHT_M = (0.5, 2.6)
# Frame Time values are often printed truncated (0.008333): snap 1/ft to an integer rate when
# within this relative distance, so 120 Hz reads as exactly 120.
RATE_SNAP_REL = 1e-4
# Fewer frames per FK chunk keeps every (3, n) temporary in L2 cache.
FK_CHUNK_FRAMES = 4096
# Motion values are written with this many decimals (1e-6 deg / 1e-6 file units).
WRITE_DECIMALS = 6


@dataclass
class BVHMotion:
    """A parsed BVH: skeleton, raw channel values, and where its units came from.

    Attributes:
        joint_names: (J,) joint names in file order (parents precede children).
        parents: (J,) int, parent index per joint, -1 for the root.
        offsets: (J, 3) OFFSET per joint, file units, parent frame.
        channels: J tuples of channel names (canonical spelling) in file order.
        end_sites: (E,) parent joint index per End Site.
        end_site_offsets: (E, 3) End Site OFFSETs, file units, parent frame.
        motion: (F, C) channel values per frame in file order; degrees for rotations, file
            units for positions.
        frame_time_s: the file's ``Frame Time`` (seconds per frame).
        units: "mm" | "cm" | "m", the file's length unit.
        up_axis: "y" | "z", the file's up axis.
        units_source: where units and up came from, e.g. "units: session, up: default"
            (argument | session | inferred | default).
        path: the file read, or None for a motion built in memory.
    """

    joint_names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[tuple[str, ...]]
    end_sites: np.ndarray
    end_site_offsets: np.ndarray
    motion: np.ndarray
    frame_time_s: float
    units: str = "cm"
    up_axis: str = "y"
    units_source: str = "units: argument, up: argument"
    path: Path | None = None
    _layout: "_ChannelLayout | None" = field(default=None, repr=False, compare=False)

    # --- shape and timing ----------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def rate_hz(self) -> float:
        """Frame rate, 1 / Frame Time, snapped to an integer when the file truncated it."""
        return rate_from_frame_time(self.frame_time_s)

    @property
    def end_site_names(self) -> list[str]:
        """Names for End Sites: ``<parent>_end`` (BVH gives them none)."""
        return [f"{self.joint_names[p]}_end" for p in self.end_sites]

    @property
    def layout(self) -> "_ChannelLayout":
        if self._layout is None:
            self._layout = _ChannelLayout.build(self.channels)
        return self._layout

    # --- per-joint channel views ------------------------------------------------------------------
    def rotation_orders(self) -> list[str]:
        """Per joint, its rotation channels' axis letters in file order ("ZXY"; "" if none)."""
        return ["".join(c[0] for c in ch if c.endswith("rotation")) for ch in self.channels]

    @property
    def rotations_deg(self) -> np.ndarray:
        """(F, J, 3) Euler angles in degrees, each joint's own channel order (see
        :meth:`rotation_orders`); zero where a joint lacks a rotation channel."""
        lay = self.layout
        padded = np.concatenate([self.motion, np.zeros((self.n_frames, 1))], axis=1)
        return padded[:, lay.rot_cols]

    @property
    def translations(self) -> np.ndarray:
        """(F, J, 3) local translation per joint, file units, parent frame: the position
        channels where present, the OFFSET otherwise."""
        lay = self.layout
        out = np.broadcast_to(self.offsets, (self.n_frames, self.n_joints, 3)).copy()
        has = lay.pos_cols >= 0
        out[:, has] = self.motion[:, lay.pos_cols[has]]
        return out

    # --- forward kinematics -----------------------------------------------------------------------
    def positions_local(self, end_sites: bool = False) -> np.ndarray:
        """Joint positions in the file's own frame and units.

        Args:
            end_sites: also return End Site positions after the joints.
        Returns:
            (F, J, 3), or (F, J + E, 3) with ``end_sites``; file units, file axes.
        """
        return forward_kinematics(self, end_sites=end_sites)

    def positions_world(self, end_sites: bool = False) -> np.ndarray:
        """Joint positions in the project's world frame.

        Args:
            end_sites: also return End Site positions after the joints (names in
                ``joint_names + end_site_names``).
        Returns:
            (F, J, 3), or (F, J + E, 3) with ``end_sites``; metres, Y-up world.
        """
        from circle_core.frames import vicon_to_world  # torch-heavy import, kept off import time

        return np.ascontiguousarray(
            vicon_to_world(self.positions_local(end_sites=end_sites), self.units, self.up_axis))

    def joint_index(self, name: str) -> int:
        """Index of a joint by name (ConfigError listing the names when absent)."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise ConfigError(self.path, f"no joint named {name!r}; joints are "
                                         f"{', '.join(self.joint_names)}", where="joint") from None

    def trimmed(self, frames: slice | tuple[int, int]) -> "BVHMotion":
        """A copy holding only ``frames`` (a slice or a [start, end) pair of raw frame indices)."""
        sl = slice(*frames) if isinstance(frames, tuple) else frames
        return BVHMotion(self.joint_names, self.parents, self.offsets, self.channels,
                         self.end_sites, self.end_site_offsets, self.motion[sl].copy(),
                         self.frame_time_s, self.units, self.up_axis, self.units_source, self.path)


def rate_from_frame_time(frame_time_s: float) -> float:
    """1 / frame_time, snapped to the nearest integer rate when within RATE_SNAP_REL."""
    rate = 1.0 / frame_time_s
    nearest = round(rate)
    if nearest > 0 and abs(nearest - rate) / rate < RATE_SNAP_REL:
        return float(nearest)
    return rate


# ------------------------------------------------------------------------------------------------
# Channel layout
# ------------------------------------------------------------------------------------------------

_AXIS = {"X": 0, "Y": 1, "Z": 2}


@dataclass
class _ChannelLayout:
    """Where each joint's values sit in a motion row.

    rot_cols: (J, 3) motion column of each joint's 1st/2nd/3rd rotation channel; ``C`` (one past
        the last column, a zero pad) where the joint has fewer than three.
    rot_axes: (J, 3) axis index (0 X, 1 Y, 2 Z) of those channels (pads get distinct axes).
    pos_cols: (J, 3) motion column of the X/Y/Z position channel, -1 where absent.
    n_channels: C, values per motion line.
    """

    rot_cols: np.ndarray
    rot_axes: np.ndarray
    pos_cols: np.ndarray
    n_channels: int

    @classmethod
    def build(cls, channels: list[tuple[str, ...]]) -> "_ChannelLayout":
        n_joints = len(channels)
        total = sum(len(c) for c in channels)
        rot_cols = np.full((n_joints, 3), total, dtype=np.int64)
        rot_axes = np.zeros((n_joints, 3), dtype=np.int64)
        pos_cols = np.full((n_joints, 3), -1, dtype=np.int64)
        col = 0
        for j, chans in enumerate(channels):
            axes = []
            for name in chans:
                axis = _AXIS[name[0]]
                if name.endswith("rotation"):
                    rot_cols[j, len(axes)] = col
                    axes.append(axis)
                else:
                    pos_cols[j, axis] = col
                col += 1
            # Pad missing rotation steps with unused axes: their angle is 0, so any axis works.
            axes += [a for a in (0, 1, 2) if a not in axes][: 3 - len(axes)]
            rot_axes[j] = axes
        return cls(rot_cols, rot_axes, pos_cols, total)


# ------------------------------------------------------------------------------------------------
# Forward kinematics
# ------------------------------------------------------------------------------------------------

def forward_kinematics(motion: BVHMotion, end_sites: bool = False,
                       chunk_frames: int = FK_CHUNK_FRAMES) -> np.ndarray:
    """All joint positions of every frame, in the file's frame and units.

    Own implementation instead of ``rotations.np_euler_to_matrix`` +
    ``skeleton.forward_kinematics_np``
    (which tests use as the independent path): fusing Euler angles into the FK and working on
    (3, n) component arrays per chunk, right-multiplying one elementary rotation at a time,
    measured 0.4 s vs 1.6 s on 100k frames x 22 joints (pybvh: 2.1-2.5 s) — the 5x FK goal.

    Args:
        motion: the parsed BVH.
        end_sites: append End Site positions after the joints.
        chunk_frames: frames per vectorised chunk.
    Returns:
        (F, J, 3) or (F, J + E, 3) float64, file units, file axes.
    """
    lay = motion.layout
    parents = motion.parents
    n_frames, n_joints = motion.n_frames, motion.n_joints
    kids = [[] for _ in range(n_joints)]
    for j in range(1, n_joints):
        kids[parents[j]].append(j)
    site_kids = [[] for _ in range(n_joints)]
    if end_sites:
        for e, p in enumerate(motion.end_sites):
            site_kids[p].append(e)
    needs_rot = [bool(kids[j] or site_kids[j]) for j in range(n_joints)]
    n_out = n_joints + (len(motion.end_sites) if end_sites else 0)
    out = np.empty((n_frames, n_out, 3), dtype=np.float64)
    offsets = np.asarray(motion.offsets, dtype=np.float64)
    site_offsets = np.asarray(motion.end_site_offsets, dtype=np.float64)
    has_pos = lay.pos_cols >= 0

    for f0 in range(0, n_frames, chunk_frames):
        f1 = min(n_frames, f0 + chunk_frames)
        n = f1 - f0
        rows = np.concatenate([motion.motion[f0:f1], np.zeros((n, 1))], axis=1).T  # (C+1, n)
        # 1. Angles of every joint's three rotation steps.  # (J, 3, n) radians
        ang = np.deg2rad(rows[lay.rot_cols])
        cos, sin = np.cos(ang), np.sin(ang)
        pos = [None] * n_joints  # (3, n) per joint
        rot = [None] * n_joints  # (3 columns, 3 rows, n) per joint: G_j
        for j in range(n_joints):
            # 2. Local translation t_j: position channels (per frame) or the OFFSET.
            if has_pos[j].any():
                t = np.repeat(offsets[j][:, None], n, axis=1)
                for a in range(3):
                    if has_pos[j, a]:
                        t[a] = rows[lay.pos_cols[j, a]]
            else:
                t = offsets[j][:, None]
            p = parents[j]
            if p < 0:
                pos[j] = np.broadcast_to(t, (3, n)).copy()
                cols = [np.broadcast_to(np.eye(3)[c][:, None], (3, n)) for c in range(3)]
            else:
                g = rot[p]
                # x_j = x_p + G_p @ t_j, column by column.  # (3, n)
                pos[j] = pos[p] + g[0] * t[0] + g[1] * t[1] + g[2] * t[2]
                cols = [g[0], g[1], g[2]]
            out[f0:f1, j] = pos[j].T
            if not needs_rot[j]:
                continue
            # 3. G_j = G_p @ R_a @ R_b @ R_c: each elementary rotation about axis k mixes the two
            #    columns i, j = k+1, k+2:  col_i' = col_i c + col_j s,  col_j' = col_j c - col_i s.
            for step in range(3):
                k = lay.rot_axes[j, step]
                i, m = (k + 1) % 3, (k + 2) % 3
                c, s = cos[j, step], sin[j, step]
                ci, cm = cols[i], cols[m]
                cols[i] = ci * c + cm * s
                cols[m] = cm * c - ci * s
            rot[j] = cols
            for e in site_kids[j]:
                o = site_offsets[e]
                out[f0:f1, n_joints + e] = (pos[j] + cols[0] * o[0] + cols[1] * o[1]
                                            + cols[2] * o[2]).T
    return out


# ------------------------------------------------------------------------------------------------
# Reading
# ------------------------------------------------------------------------------------------------

def read_bvh(path: str | Path, units: str | None = None, up: str | None = None,
             engine: str = "auto") -> BVHMotion:
    """Read a BVH file.

    Args:
        path: the .bvh file.
        units: "mm" | "cm" | "m"; None to take it from session.json or infer it.
        up: "y" | "z"; None to take it from session.json or default to "y".
        engine: MOTION parser: "numba" (fast, needs numba), "arrow" (pyarrow), or "auto".
    Returns:
        the :class:`BVHMotion`.
    Raises:
        BVHError: malformed file (naming the line); ConfigError: bad or uninferable units/up.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise BVHError(path, f"cannot read: {e.strerror or e}") from None
    header, frames_line, n_frames, frame_time, data_start, data_line = _split_header(data, path)
    names, parents, offsets, channels, end_parents, end_offsets = _parse_hierarchy(header, path)
    n_channels = sum(len(c) for c in channels)
    if n_frames == 0:
        raise BVHError(path, "the file declares 0 frames", where=f"line {frames_line}")
    if n_channels == 0:
        raise BVHError(path, "the hierarchy declares no channels", where="line 1")
    values = _parse_motion(data, data_start, data_line, n_frames, n_channels, path, engine)
    units, up, source = _resolve_units(path, units, up, offsets, parents, end_parents, end_offsets)
    return BVHMotion(names, parents, offsets, channels, end_parents, end_offsets,
                     values.reshape(n_frames, n_channels), frame_time, units, up, source, path)


_MOTION_RE = re.compile(rb"^[ \t]*MOTION[ \t]*\r?$", re.MULTILINE)


def _split_header(data: bytes, path: Path):
    """Find MOTION, Frames and Frame Time; return the header text and where the values start."""
    m = _MOTION_RE.search(data)
    if m is None:
        n_lines = data.count(b"\n") + 1
        raise BVHError(path, "no MOTION section (expected a line 'MOTION' after the HIERARCHY)",
                       where=f"line {n_lines}")
    try:
        header = data[:m.start()].decode("utf-8")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise BVHError(path, "the hierarchy is not text (UTF-8)", where=f"line {line}") from None
    line_no = header.count("\n") + 1  # the MOTION line
    nl = data.find(b"\n", m.end())
    pos = len(data) if nl < 0 else nl + 1  # start of the line after MOTION
    found: dict[str, tuple[int, str]] = {}
    while len(found) < 2:
        nl = data.find(b"\n", pos)
        if nl < 0 and pos >= len(data):
            want = "Frames:" if "frames" not in found else "Frame Time:"
            raise BVHError(path, f"file ends before the '{want}' line", where=f"line {line_no}")
        raw = " ".join(data[pos: nl if nl >= 0 else len(data)].decode("utf-8", "replace").split())
        line_no += 1
        pos = (nl + 1) if nl >= 0 else len(data)
        if not raw:
            continue
        low = raw.lower()
        if low.startswith("frames:") and "frames" not in found:
            found["frames"] = (line_no, raw.split(":", 1)[1].strip())
        elif low.startswith("frame time:") and "time" not in found:
            found["time"] = (line_no, raw.split(":", 1)[1].strip())
        else:
            want = "Frames: N" if "frames" not in found else "Frame Time: T"
            raise BVHError(path, f"expected '{want}', got {raw[:40]!r}", where=f"line {line_no}")
    frames_line, frames_txt = found["frames"]
    try:
        n_frames = int(frames_txt)
    except ValueError:
        raise BVHError(path, f"Frames must be an integer, got {frames_txt!r}",
                       where=f"line {frames_line}") from None
    if n_frames < 0:
        raise BVHError(path, f"Frames must be >= 0, got {n_frames}", where=f"line {frames_line}")
    time_line, time_txt = found["time"]
    try:
        frame_time = float(time_txt)
    except ValueError:
        raise BVHError(path, f"Frame Time must be a number, got {time_txt!r}",
                       where=f"line {time_line}") from None
    if not (frame_time > 0 and math.isfinite(frame_time)):
        raise BVHError(path, f"Frame Time must be > 0, got {time_txt}", where=f"line {time_line}")
    return header, frames_line, n_frames, frame_time, pos, line_no + 1


def _parse_hierarchy(header: str, path: Path):
    """Recursive-descent parse of HIERARCHY over (token, line) pairs."""
    tokens: list[tuple[str, int]] = []
    for no, line in enumerate(header.splitlines(), start=1):
        tokens.extend((t, no) for t in line.split())
    last_line = max(1, header.count("\n") + 1)
    state = {"i": 0}

    def peek():
        return tokens[state["i"]] if state["i"] < len(tokens) else ("", last_line)

    def take(expected: str | None = None) -> tuple[str, int]:
        tok, no = peek()
        if not tok:
            raise BVHError(path, f"hierarchy ends early; expected {expected or 'more'}",
                           where=f"line {no}")
        if expected is not None and tok != expected:
            raise BVHError(path, f"expected {expected!r}, got {tok!r}", where=f"line {no}")
        state["i"] += 1
        return tok, no

    def take_floats(k: int, what: str) -> list[float]:
        vals = []
        for _ in range(k):
            tok, no = take()
            try:
                vals.append(float(tok))
            except ValueError:
                raise BVHError(path, f"non-numeric {what} value {tok!r}",
                               where=f"line {no}") from None
        return vals

    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    end_parents: list[int] = []
    end_offsets: list[list[float]] = []

    def joint_block(name: str, parent: int, no: int) -> None:
        index = len(names)
        names.append(name)
        parents.append(parent)
        offsets.append([0.0, 0.0, 0.0])
        channels.append(())
        take("{")
        while True:
            tok, tno = peek()
            if tok == "OFFSET":
                take()
                offsets[index] = take_floats(3, "OFFSET")
            elif tok == "CHANNELS":
                take()
                count_tok, cno = take()
                try:
                    count = int(count_tok)
                except ValueError:
                    raise BVHError(path, f"CHANNELS count must be an integer, got {count_tok!r}",
                                   where=f"line {cno}") from None
                if not 0 <= count <= 6:
                    raise BVHError(path, f"CHANNELS count must be 0..6, got {count}",
                                   where=f"line {cno}")
                chans = []
                for _ in range(count):
                    ctok, cno = take()
                    canon = _CHANNEL_LOOKUP.get(ctok.lower())
                    if canon is None:
                        raise BVHError(path, f"unknown channel {ctok!r}; expected one of "
                                             f"{', '.join(CHANNEL_NAMES)}", where=f"line {cno}")
                    if canon in chans:
                        raise BVHError(path, f"channel {canon} listed twice for joint {name!r}",
                                       where=f"line {cno}")
                    chans.append(canon)
                channels[index] = tuple(chans)
            elif tok == "JOINT":
                take()
                child, cno = take()
                joint_block(child, index, cno)
            elif tok == "End":
                _, eno = take()
                take("Site")
                take("{")
                site_offset = [0.0, 0.0, 0.0]
                while peek()[0] == "OFFSET":
                    take()
                    site_offset = take_floats(3, "End Site OFFSET")
                take("}")
                end_parents.append(index)
                end_offsets.append(site_offset)
            elif tok == "}":
                take()
                return
            elif not tok:
                raise BVHError(path, f"joint {name!r} (line {no}) is never closed with '}}'",
                               where=f"line {tno}")
            else:
                raise BVHError(path, f"unexpected {tok!r} in joint {name!r}; expected OFFSET, "
                                     f"CHANNELS, JOINT, End Site or '}}'", where=f"line {tno}")

    tok, no = peek()
    if tok != "HIERARCHY":
        raise BVHError(path, f"expected 'HIERARCHY' at the start, got {tok[:40]!r}",
                       where=f"line {no}")
    take()
    take("ROOT")
    root, no = take()
    joint_block(root, -1, no)
    tok, no = peek()
    if tok == "ROOT":
        raise BVHError(path, "a second ROOT: only single-skeleton files are supported",
                       where=f"line {no}")
    if tok:
        raise BVHError(path, f"unexpected {tok!r} after the ROOT block; expected MOTION",
                       where=f"line {no}")
    return (names, np.asarray(parents, dtype=np.int64), np.asarray(offsets, dtype=np.float64),
            channels, np.asarray(end_parents, dtype=np.int64),
            np.asarray(end_offsets, dtype=np.float64).reshape(-1, 3))


# --- MOTION block --------------------------------------------------------------------------------

def _scan_motion(buf, start, out, line_counts, line_index):
    """One pass over the MOTION bytes: parse every number, count values per non-empty line.

    Plain Python so tests can run it unjitted as the naive path; numba compiles it for real use.
    Numbers: ``[+-]digits[.digits][(e|E)[+-]digits]``. The value is ``m * 10**e`` with the
    integer mantissa m: for m < 2**53 and |e| <= 22 that is one correctly rounded operation,
    bit-identical to strtod (Clinger's fast path).

    Args:
        buf: (B,) uint8 file bytes (a numpy array for numba; ``bytes`` when run unjitted, so
            that indexing yields Python ints rather than wrapping uint8).
        start: byte offset of the first MOTION value line.
        out: (V,) float64 output, V = expected values; filled in order.
        line_counts: (L,) int64, values on each non-empty line (L = expected frames).
        line_index: (L,) int64, physical line offset (0 = first value line) of each.
    Returns:
        (status, n_values, n_lines, byte_pos): status 0 ok, 1 bad token starting at byte_pos,
        2 more values or lines than expected (the first extra starts at byte_pos).
    """
    n = len(buf)
    cap_v = out.shape[0]
    cap_l = line_counts.shape[0]
    i = start
    k = 0
    n_lines = 0
    phys = 0
    on_line = 0
    while i < n:
        ch = buf[i]
        if ch == 10:  # '\n'
            if on_line > 0:
                line_counts[n_lines] = on_line
                line_index[n_lines] = phys
                n_lines += 1
                on_line = 0
            phys += 1
            i += 1
            continue
        if ch == 32 or ch == 9 or ch == 13:  # space, tab, '\r'
            i += 1
            continue
        tok = i
        if on_line == 0 and n_lines >= cap_l:
            return 2, k, n_lines, tok
        if k >= cap_v:
            return 2, k, n_lines, tok
        neg = False
        if ch == 45:  # '-'
            neg = True
            i += 1
        elif ch == 43:  # '+'
            i += 1
        mant = 0
        n_dig = 0
        exp10 = 0
        seen_dot = False
        while i < n:
            ch = buf[i]
            if 48 <= ch <= 57:
                if n_dig < 18:
                    mant = mant * 10 + (ch - 48)
                    if seen_dot:
                        exp10 -= 1
                elif not seen_dot:
                    exp10 += 1  # digits past 18 only scale the integer part
                n_dig += 1
                i += 1
            elif ch == 46 and not seen_dot:  # '.'
                seen_dot = True
                i += 1
            else:
                break
        if n_dig == 0:
            return 1, k, n_lines, tok
        if i < n and (buf[i] == 101 or buf[i] == 69):  # 'e' / 'E'
            i += 1
            eneg = False
            if i < n and (buf[i] == 45 or buf[i] == 43):
                eneg = buf[i] == 45
                i += 1
            e_dig = 0
            e_val = 0
            while i < n and 48 <= buf[i] <= 57:
                if e_val < 10000:
                    e_val = e_val * 10 + (buf[i] - 48)
                e_dig += 1
                i += 1
            if e_dig == 0:
                return 1, k, n_lines, tok
            exp10 += -e_val if eneg else e_val
        if i < n and not (buf[i] == 32 or buf[i] == 9 or buf[i] == 13 or buf[i] == 10):
            return 1, k, n_lines, tok  # junk glued to a number: '1.5abc'
        value = float(mant)
        if exp10 > 0:
            value = value * 10.0 ** exp10 if exp10 <= 22 else value * math.pow(10.0, exp10)
        elif exp10 < 0:
            value = value / 10.0 ** (-exp10) if exp10 >= -22 else value * math.pow(10.0, exp10)
        out[k] = -value if neg else value
        k += 1
        on_line += 1
    if on_line > 0:
        if n_lines >= cap_l:
            return 2, k, n_lines, n
        line_counts[n_lines] = on_line
        line_index[n_lines] = phys
        n_lines += 1
    return 0, k, n_lines, n


_NUMBA_SCAN = None


def _numba_scan():
    """The jitted scanner (compiled once per machine; numba caches it in __pycache__)."""
    global _NUMBA_SCAN
    if _NUMBA_SCAN is None:
        import numba

        _NUMBA_SCAN = numba.njit(cache=True, nogil=True)(_scan_motion)
    return _NUMBA_SCAN


def numba_available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def _scan_arrow(data: bytes, start: int, n_values: int, n_lines_max: int):
    """pyarrow fallback with the same outputs as :func:`_scan_motion` (no per-value loop in Python).

    Lines are cut at '\\n' with numpy, trimmed and split on whitespace by pyarrow, and the tokens
    cast to float64 with pyarrow's parser. On a bad token the slow path finds it.
    """
    import pyarrow as pa
    import pyarrow.compute as pc

    buf = np.frombuffer(data, dtype=np.uint8)
    nl = np.flatnonzero(buf[start:] == 10) + start
    bounds = np.concatenate([[start], nl + 1, [len(data)]]).astype(np.int64)
    if bounds[-1] == bounds[-2]:
        bounds = bounds[:-1]
    lines = pa.Array.from_buffers(pa.large_string(), len(bounds) - 1,
                                  [None, pa.py_buffer(bounds), pa.py_buffer(data)])
    lines = pc.ascii_trim_whitespace(lines)
    nonempty = np.flatnonzero(pc.binary_length(lines).to_numpy(zero_copy_only=False) > 0)
    kept = lines.take(pa.array(nonempty))
    parts = pc.ascii_split_whitespace(kept)
    counts = pc.list_value_length(parts).to_numpy(zero_copy_only=False).astype(np.int64)
    out = np.empty(n_values, dtype=np.float64)
    line_counts = np.zeros(n_lines_max, dtype=np.int64)
    line_index = np.zeros(n_lines_max, dtype=np.int64)
    total = int(counts.sum())
    n_lines = min(len(counts), n_lines_max)
    line_counts[:n_lines] = counts[:n_lines]
    line_index[:n_lines] = nonempty[:n_lines]
    if len(counts) > n_lines_max or total > n_values:
        return _slow_error_scan(data, start, n_values, n_lines_max)
    try:
        out[:total] = parts.flatten().cast(pa.float64()).to_numpy(zero_copy_only=False)
    except (pa.ArrowInvalid, ValueError):
        return _slow_error_scan(data, start, n_values, n_lines_max)
    # pyarrow also accepts 'nan' and 'inf'; BVH values must be finite numbers.
    if not np.isfinite(out[:total]).all():
        return _slow_error_scan(data, start, n_values, n_lines_max)
    return 0, total, n_lines, len(data), out, line_counts, line_index


def _slow_error_scan(data: bytes, start: int, n_values: int, n_lines_max: int):
    """Rescan with the unjitted scanner to locate a problem pyarrow only reported in bulk
    (or to parse a token form pyarrow rejects but the scanner accepts)."""
    out = np.empty(n_values)
    counts = np.zeros(n_lines_max, np.int64)
    index = np.zeros(n_lines_max, np.int64)
    return (*_scan_motion(data, start, out, counts, index), out, counts, index)


def _parse_motion(data: bytes, start: int, first_line: int, n_frames: int, n_channels: int,
                  path: Path, engine: str) -> np.ndarray:
    """Parse and check the MOTION values: (F * C,) float64, or BVHError naming the line."""
    n_values = n_frames * n_channels
    auto = engine == "auto"
    if auto:
        engine = "numba" if numba_available() else "arrow"
    if engine == "numba":
        try:
            scan = _numba_scan()
        except Exception as e:  # a numba that cannot compile here: use the fallback
            if not auto:
                raise
            warnings.warn(f"numba unusable ({type(e).__name__}: {e}); parsing with pyarrow")
            engine = "arrow"
    if engine == "numba" or engine == "python":
        buf = np.frombuffer(data, dtype=np.uint8) if engine == "numba" else data
        out = np.empty(n_values, dtype=np.float64)
        counts = np.zeros(n_frames, dtype=np.int64)
        index = np.zeros(n_frames, dtype=np.int64)
        scan = scan if engine == "numba" else _scan_motion
        status, k, n_lines, pos = scan(buf, start, out, counts, index)
    elif engine == "arrow":
        status, k, n_lines, pos, out, counts, index = _scan_arrow(data, start, n_values, n_frames)
    else:
        raise ConfigError(path, f"unknown BVH parse engine {engine!r}: numba, arrow or python",
                          where="engine")

    def line_at(byte_pos: int) -> int:
        return first_line + data.count(b"\n", start, byte_pos)

    if status == 1:
        end = pos
        while end < len(data) and data[end] not in b" \t\r\n":
            end += 1
        tok = data[pos:end].decode("utf-8", "replace")
        raise BVHError(path, f"non-numeric value {tok[:40]!r} in the MOTION block",
                       where=f"line {line_at(pos)}")
    # A line with the wrong count is the root cause of any overflow after it: report it first.
    bad = np.flatnonzero(counts[:n_lines] != n_channels)
    if bad.size:
        b = int(bad[0])
        raise BVHError(path, f"expected {n_channels} values (from CHANNELS), got "
                             f"{int(counts[b])}", where=f"line {first_line + int(index[b])}")
    if status == 2:
        raise BVHError(path, f"more motion values than the declared Frames: {n_frames} x "
                             f"{n_channels} channels", where=f"line {line_at(pos)}")
    if n_lines < n_frames:
        missing = first_line + (int(index[n_lines - 1]) + 1 if n_lines else 0)
        raise BVHError(path, f"truncated: Frames: {n_frames} declared but the file ends after "
                             f"{n_lines} frames", where=f"line {missing}")
    return out


# --- units / up -----------------------------------------------------------------------------------

def _resolve_units(path: Path, units, up, offsets, parents, end_parents, end_offsets):
    """Units and up axis from the arguments, session.json, or inference (see module docstring)."""
    from circle_core.frames import UNIT_SCALE, vicon_frame

    units_from = up_from = "argument"
    if units is None or up is None:
        session = path.parent.parent / "session.json"
        mocap = {}
        if session.is_file():
            try:
                mocap = json.loads(session.read_text()).get("mocap", {}) or {}
            except (OSError, ValueError, AttributeError):
                mocap = {}
        if units is None and mocap.get("units") is not None:
            units, units_from = mocap["units"], "session"
        if up is None and mocap.get("up_axis") is not None:
            up, up_from = mocap["up_axis"], "session"
    if up is None:
        up, up_from = "y", "default"
    up = up.lower() if isinstance(up, str) else up
    if units is None:
        height = _rest_height(offsets, parents, end_parents, end_offsets, up)
        fits = [u for u, s in UNIT_SCALE.items()
                if HUMAN_HEIGHT_M[0] <= height * s <= HUMAN_HEIGHT_M[1]]
        if len(fits) != 1:
            raise ConfigError(path, f"cannot infer the BVH's units: rest-pose height is "
                                    f"{height:.4g} file units, a human height "
                                    f"({HUMAN_HEIGHT_M[0]}-{HUMAN_HEIGHT_M[1]} m) in "
                                    f"{'none' if not fits else ' and '.join(fits)} of mm/cm/m; "
                                    f"pass --units mm|cm|m", where="units")
        units, units_from = fits[0], "inferred"
    vicon_frame(units, up, path)  # validates both (ConfigError naming the value)
    return units, up, f"units: {units_from}, up: {up_from}"


def _rest_height(offsets, parents, end_parents, end_offsets, up: str) -> float:
    """Extent along the up axis of the rest pose (joints + End Sites), file units."""
    rest = np.zeros_like(offsets)
    for j in range(len(parents)):
        rest[j] = offsets[j] + (rest[parents[j]] if parents[j] >= 0 else 0.0)
    pts = [rest]
    if len(end_parents):
        pts.append(rest[end_parents] + end_offsets)
    allp = np.concatenate(pts)
    axis = 2 if up == "z" else 1
    return float(allp[:, axis].max() - allp[:, axis].min())


# ------------------------------------------------------------------------------------------------
# Writing
# ------------------------------------------------------------------------------------------------

def format_bvh(motion: BVHMotion, frames: slice | tuple[int, int] | None = None) -> str:
    """The BVH text of ``motion`` (optionally only ``frames``), tab-indented."""
    sl = (slice(None) if frames is None else
          slice(*frames) if isinstance(frames, tuple) else frames)
    values = np.asarray(motion.motion[sl], dtype=np.float64)
    kids = [[] for _ in motion.joint_names]
    for j in range(1, motion.n_joints):
        kids[int(motion.parents[j])].append(j)
    sites = [[] for _ in motion.joint_names]
    for e, p in enumerate(motion.end_sites):
        sites[int(p)].append(e)
    # A BVH lists joints depth first; when ours are in another order (SMPL's breadth-first
    # tree), the motion columns are permuted to match the written hierarchy.
    order: list[int] = []
    stack = [0]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(kids[j]))
    starts = np.cumsum([0] + [len(c) for c in motion.channels])
    cols = np.concatenate([np.arange(starts[j], starts[j + 1]) for j in order]).astype(np.int64)
    values = values[:, cols]
    out = ["HIERARCHY"]

    def fmt3(v) -> str:
        return " ".join(f"{float(x):.{WRITE_DECIMALS}f}" for x in v)

    def emit(j: int, depth: int) -> None:
        ind = "\t" * depth
        out.append(f"{ind}{'ROOT' if depth == 0 else 'JOINT'} {motion.joint_names[j]}")
        out.append(f"{ind}{{")
        out.append(f"{ind}\tOFFSET {fmt3(motion.offsets[j])}")
        chans = motion.channels[j]
        out.append(f"{ind}\tCHANNELS {len(chans)}" + "".join(f" {c}" for c in chans))
        for c in kids[j]:
            emit(c, depth + 1)
        for e in sites[j]:
            out.append(f"{ind}\tEnd Site")
            out.append(f"{ind}\t{{")
            out.append(f"{ind}\t\tOFFSET {fmt3(motion.end_site_offsets[e])}")
            out.append(f"{ind}\t}}")
        out.append(f"{ind}}}")

    emit(0, 0)
    out.append("MOTION")
    out.append(f"Frames: {len(values)}")
    out.append(f"Frame Time: {motion.frame_time_s:.10g}")
    row = " ".join([f"%.{WRITE_DECIMALS}f"] * values.shape[1])
    out.extend(row % tuple(r) for r in values.tolist())
    return "\n".join(out) + "\n"


def write_bvh(path: str | Path, motion: BVHMotion,
              frames: slice | tuple[int, int] | None = None) -> Path:
    """Atomically write ``motion`` (or only ``frames`` of it: a slice or [start, end)) as BVH.

    Reads back with :func:`read_bvh` to the same skeleton and values within 1e-6 (print precision).
    """
    if not motion.n_joints:
        raise ValueError("cannot write a BVH with no joints")
    return write_text(path, format_bvh(motion, frames))


def make_motion(joint_names, parents, offsets, channels, motion, rate_hz: float,
                end_sites=(), end_site_offsets=None, units: str = "mm",
                up_axis: str = "z") -> BVHMotion:
    """Build a :class:`BVHMotion` in memory (the studio's writer input).

    Args:
        joint_names: (J,) names; parents (J,) with parents before children, -1 for the root.
        offsets: (J, 3) file units, parent frame.
        channels: J sequences of channel names (e.g. 6 per joint, Shogun style).
        motion: (F, C) values in channel order (degrees, file units).
        rate_hz: frames per second.
        end_sites: (E,) parent joint per End Site; end_site_offsets (E, 3).
        units, up_axis: the file's unit and up axis (not stored in the BVH itself).
    """
    chans = []
    for j, ch in enumerate(channels):
        canon = []
        for c in ch:
            name = _CHANNEL_LOOKUP.get(str(c).lower())
            if name is None:
                raise ConfigError(None, f"unknown channel {c!r} for joint {joint_names[j]!r}",
                                  where=f"channels[{j}]")
            canon.append(name)
        chans.append(tuple(canon))
    parents = np.asarray(parents, dtype=np.int64)
    motion = np.asarray(motion, dtype=np.float64)
    n_ch = sum(len(c) for c in chans)
    if motion.ndim != 2 or motion.shape[1] != n_ch:
        raise ValueError(f"motion must be (F, {n_ch}) for these channels, not {motion.shape}")
    if len(parents) != len(joint_names) or parents[0] != -1 or any(
            not 0 <= parents[j] < j for j in range(1, len(parents))):
        raise ValueError("parents must list -1 for joint 0 and an earlier joint for the others")
    end_sites = np.asarray(end_sites, dtype=np.int64).reshape(-1)
    eo = np.zeros((len(end_sites), 3)) if end_site_offsets is None else np.asarray(
        end_site_offsets, dtype=np.float64).reshape(-1, 3)
    offsets = np.asarray(offsets, dtype=np.float64).reshape(-1, 3)
    return BVHMotion(list(joint_names), parents, offsets,
                     chans, end_sites, eo, motion, 1.0 / float(rate_hz), units, up_axis,
                     "units: argument, up: argument", None)


__all__ = [
    "BVHMotion", "CHANNEL_NAMES", "read_bvh", "write_bvh", "format_bvh", "make_motion",
    "forward_kinematics", "rate_from_frame_time", "numba_available",
]
