"""Marker layouts: which body vertex each marker label sits on, how far off the skin, how trusted.

A layout is a JSON file (``circle.marker-layout/1``), MoSh++-style::

    {"format": "circle.marker-layout/1", "name": "plug-in-gait", "body_model": "anny",
     "num_vertices": 13718, "markers": [{"label": "LFHD", "vertex": 9310, "offset_m": 0.0095,
     "weight": 1.0, "rule": "head front, left"}, ...]}

Shipped layouts live in ``circle_core/fitting/layouts/`` (``load_layout("plug-in-gait")``); a user
passes a path to their own. Their vertex ids are derived on anny's default body in its rest pose,
scripted (``python -m circle_core.fitting.layout --build``, deterministic):

- ``plug-in-gait`` (39 markers): this module's anatomical rules - each casts a ray from a
  joint-based anchor in an anatomical direction and takes the outermost skin vertex near the
  ray among the vertices bound to the named joints;
- ``studio`` (53 markers: Plug-in Gait + 14 extras): the studio's own placement rules
  (``circle_core.studio.markers``), so labels and vertices are the studio's.

Stage I refines each marker's placement per subject, so a layout only has to be right to a few
centimetres (markers further off than their latent slide can fix are dropped with a warning).

Labels are matched to a C3D's labels case-insensitively after dropping a ``Subject:`` prefix.
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from circle_core.atomic import write_json
from circle_core.errors import SchemaError

logger = logging.getLogger(__name__)

LAYOUT_FORMAT = "circle.marker-layout/1"
LAYOUTS_DIR = Path(__file__).resolve().parent / "layouts"
DEFAULT_OFFSET_M = 0.0095  # MoSh++ body-marker distance from the skin


@dataclass(frozen=True)
class MarkerSpec:
    """One marker of a layout.

    Attributes:
        label: marker name as in the C3D (e.g. ``"LFHD"``).
        vertex: body-model vertex id the marker sits over.
        offset_m: distance of the marker centre from the skin along the normal, metres.
        weight: relative trust of the marker in the data term (1 = normal).
        rule: how the vertex was chosen (documentation only).
    """

    label: str
    vertex: int
    offset_m: float = DEFAULT_OFFSET_M
    weight: float = 1.0
    rule: str = ""


@dataclass
class LayoutMatch:
    """A layout matched against one C3D's labels.

    Attributes:
        layout_index: (K,) indices into the layout's markers that the C3D has.
        data_index: (K,) the matching column of the C3D's markers array.
        missing: layout labels absent from the C3D (warn-level: fit with the rest).
        unused: C3D labels the layout does not name (model outputs, unlabelled points).
        duplicates: C3D labels seen more than once (the first is used).
    """

    layout_index: np.ndarray
    data_index: np.ndarray
    missing: list[str] = field(default_factory=list)
    unused: list[str] = field(default_factory=list)
    duplicates: list[str] = field(default_factory=list)


def normalise_label(label: str) -> str:
    """``"Subject:LFHD "`` -> ``"LFHD"``: drop the subject prefix and blanks, upper-case."""
    return str(label).strip().rsplit(":", 1)[-1].strip().upper()


@dataclass
class MarkerLayout:
    """A marker layout (see the module docstring for the JSON form).

    Attributes:
        name: layout name (the shipped file's stem).
        body_model: body-model name the vertex ids refer to (``"anny"``).
        num_vertices: vertex count of that model's mesh (checked at fit time).
        markers: the markers, in a fixed order that every fit array follows.
    """

    name: str
    body_model: str
    num_vertices: int
    markers: list[MarkerSpec]
    description: str = ""

    def __post_init__(self) -> None:
        seen: set[str] = set()
        for m in self.markers:
            key = normalise_label(m.label)
            if key in seen:
                raise SchemaError(None, f"marker label {m.label!r} appears twice",
                                  where=f"layout {self.name!r}")
            seen.add(key)

    # -- arrays in marker order --

    @property
    def labels(self) -> list[str]:
        return [m.label for m in self.markers]

    @property
    def vertex_ids(self) -> np.ndarray:
        """(M,) int64 body vertex ids."""
        return np.array([m.vertex for m in self.markers], dtype=np.int64)

    @property
    def offsets_m(self) -> np.ndarray:
        """(M,) float64 marker distance from the skin, metres."""
        return np.array([m.offset_m for m in self.markers], dtype=np.float64)

    @property
    def weights(self) -> np.ndarray:
        """(M,) float64 data-term weights."""
        return np.array([m.weight for m in self.markers], dtype=np.float64)

    def __len__(self) -> int:
        return len(self.markers)

    def subset(self, indices: Sequence[int]) -> "MarkerLayout":
        """A layout of only ``indices`` (in that order)."""
        return MarkerLayout(self.name, self.body_model, self.num_vertices,
                            [self.markers[i] for i in indices], self.description)

    def check_body(self, body) -> None:
        """Raise SchemaError unless the vertex ids fit ``body``'s mesh."""
        if body.name != self.body_model or body.num_vertices != self.num_vertices:
            raise SchemaError(None, f"layout is for body model {self.body_model!r} with "
                                    f"{self.num_vertices} vertices, the fit uses {body.name!r} "
                                    f"with {body.num_vertices}", where=f"layout {self.name!r}")

    # -- matching --

    def match(self, labels: Sequence[str]) -> LayoutMatch:
        """Match against a C3D's labels (case-insensitive, ``Subject:`` prefixes dropped)."""
        column: dict[str, int] = {}
        duplicates = []
        for i, label in enumerate(labels):
            key = normalise_label(label)
            if key in column:
                duplicates.append(str(label))
                continue
            column[key] = i
        layout_index, data_index, missing = [], [], []
        for k, m in enumerate(self.markers):
            key = normalise_label(m.label)
            if key in column:
                layout_index.append(k)
                data_index.append(column.pop(key))
            else:
                missing.append(m.label)
        unused = [str(labels[i]) for i in sorted(column.values())]
        return LayoutMatch(np.array(layout_index, dtype=np.int64),
                           np.array(data_index, dtype=np.int64), missing, unused, duplicates)

    # -- JSON --

    def to_json(self) -> dict:
        return {
            "format": LAYOUT_FORMAT,
            "name": self.name,
            "description": self.description,
            "body_model": self.body_model,
            "num_vertices": self.num_vertices,
            "markers": [{"label": m.label, "vertex": m.vertex, "offset_m": m.offset_m,
                         "weight": m.weight, "rule": m.rule} for m in self.markers],
        }

    def save(self, path: str | Path) -> Path:
        return write_json(path, self.to_json())

    @classmethod
    def from_json(cls, obj: dict, path: str | Path | None = None) -> "MarkerLayout":
        """Parse and validate a layout JSON object (SchemaError naming the field on failure)."""
        def need(container: dict, key: str, types, where: str):
            if not isinstance(container, dict) or key not in container:
                raise SchemaError(path, f"missing field {key!r}", where=where)
            value = container[key]
            if not isinstance(value, types) or isinstance(value, bool):  # bool is an int
                raise SchemaError(path, f"{key!r} must be {_type_names(types)}, not "
                                        f"{type(value).__name__}", where=where)
            return value

        if not isinstance(obj, dict):
            raise SchemaError(path, f"a layout must be a JSON object, not {type(obj).__name__}")
        fmt = obj.get("format")
        if fmt != LAYOUT_FORMAT:
            raise SchemaError(path, f"format must be {LAYOUT_FORMAT!r}, not {fmt!r}",
                              where="field format")
        name = need(obj, "name", str, "field name")
        body_model = need(obj, "body_model", str, "field body_model")
        num_vertices = need(obj, "num_vertices", int, "field num_vertices")
        raw = need(obj, "markers", list, "field markers")
        if not raw:
            raise SchemaError(path, "a layout needs at least one marker", where="field markers")
        markers = []
        for i, m in enumerate(raw):
            where = f"field markers[{i}]"
            label = need(m, "label", str, where)
            vertex = need(m, "vertex", int, where)
            if not 0 <= vertex < num_vertices:
                raise SchemaError(path, f"vertex must be in [0, {num_vertices}), got {vertex}",
                                  where=f"{where}.vertex")
            offset = float(m.get("offset_m", DEFAULT_OFFSET_M))
            weight = float(m.get("weight", 1.0))
            if not (0.0 <= offset < 0.1):
                raise SchemaError(path, f"offset_m must be in [0, 0.1) m, got {offset}",
                                  where=f"{where}.offset_m")
            if not weight >= 0:
                raise SchemaError(path, f"weight must be >= 0, got {weight}",
                                  where=f"{where}.weight")
            markers.append(MarkerSpec(label, vertex, offset, weight, str(m.get("rule", ""))))
        try:
            return cls(name, body_model, num_vertices, markers, str(obj.get("description", "")))
        except SchemaError as e:
            raise SchemaError(path, e.message, where=e.where) from None

    @classmethod
    def load(cls, path: str | Path) -> "MarkerLayout":
        path = Path(path)
        try:
            obj = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise SchemaError(path, "layout file not found") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise SchemaError(path, f"not valid JSON: {e}") from None
        return cls.from_json(obj, path)


def _type_names(types) -> str:
    types = types if isinstance(types, tuple) else (types,)
    return " or ".join({str: "a string", int: "an integer", list: "a list",
                        float: "a number"}.get(t, t.__name__) for t in types)


def shipped_layouts() -> list[str]:
    """Names of the layouts shipped with circle."""
    return sorted(p.stem for p in LAYOUTS_DIR.glob("*.json"))


def load_layout(name_or_path: str | Path) -> MarkerLayout:
    """A shipped layout by name (``"plug-in-gait"``, ``"studio"``) or a user's JSON file by path."""
    p = Path(name_or_path)
    if p.suffix.lower() == ".json" or p.exists():
        return MarkerLayout.load(p)
    shipped = LAYOUTS_DIR / f"{name_or_path}.json"
    if shipped.exists():
        return MarkerLayout.load(shipped)
    raise SchemaError(None, f"no layout {str(name_or_path)!r}: expected a JSON path or one of "
                            f"{shipped_layouts()}", where="layout")


# --- building the shipped layouts from anatomical rules ----------------------------------------

@dataclass(frozen=True)
class PlacementRule:
    """Where a marker goes on the rest-pose body.

    Attributes:
        label: marker label.
        anchor: (3,) metres, Y-up rest frame: a point inside the body segment.
        direction: (3,) unit vector: the anatomical direction from the anchor to the marker.
        joints: SMPL-X joint indices; candidate vertices must be bound mostly to one of them.
        text: the rule in words (kept in the JSON).
    """

    label: str
    anchor: np.ndarray
    direction: np.ndarray
    joints: tuple[int, ...]
    text: str


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _orthogonal(v, axis) -> np.ndarray:
    """Unit part of ``v`` orthogonal to ``axis``."""
    axis = _unit(axis)
    v = np.asarray(v, dtype=np.float64)
    return _unit(v - np.dot(v, axis) * axis)


def anatomical_rules(rest_joints: np.ndarray, rest_vertices: np.ndarray,
                     skin_weights: np.ndarray, skin_ids: np.ndarray) -> list[PlacementRule]:
    """Placement rules of the 39 Plug-in Gait full-body markers.

    Args:
        rest_joints: (22, 3) metres, rest pose (A-pose), Y up, body facing -Z, right side +X.
        rest_vertices: (V, 3) metres, same frame.
        skin_weights: (V, 22) skinning weights.
        skin_ids: (N,) outer-skin vertex ids (hand geometry is read from them).
    Returns:
        rules, Plug-in Gait order (head, torso, arms, pelvis, legs), left before right.
    """
    from circle_core.skeleton import SMPLX_JOINT_NAMES

    J = {n: rest_joints[i] for i, n in enumerate(SMPLX_JOINT_NAMES)}
    ix = {n: i for i, n in enumerate(SMPLX_JOINT_NAMES)}
    up, fwd = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, -1.0])
    dominant = skin_weights.argmax(axis=1)
    rules: list[PlacementRule] = []

    def add(label, anchor, direction, joints, text):
        rules.append(PlacementRule(label, np.asarray(anchor, float), _unit(direction),
                                   tuple(ix[j] for j in joints), text))

    head_h = J["head"] + 0.07 * up  # forehead / back-of-head band, ~7 cm above the head joint
    for side, sgn in (("L", -1.0), ("R", 1.0)):
        lat = np.array([sgn, 0.0, 0.0])
        add(f"{side}FHD", head_h, fwd + 0.6 * lat, ["head"], "head front, above the temple")
    for side, sgn in (("L", -1.0), ("R", 1.0)):
        lat = np.array([sgn, 0.0, 0.0])
        add(f"{side}BHD", head_h, -fwd + 0.6 * lat, ["head"], "head back, same band as front")
    add("C7", J["neck"] - 0.02 * up, -fwd, ["neck", "spine3", "left_collar", "right_collar"],
        "7th cervical vertebra: back of the neck base")
    add("T10", J["spine3"] + 0.03 * up, -fwd, ["spine2", "spine3"],
        "10th thoracic vertebra: mid back")
    clav_h = np.array([0.0, J["left_collar"][1], J["neck"][2]])
    add("CLAV", clav_h, fwd, ["spine3", "neck", "left_collar", "right_collar"],
        "jugular notch: top of the sternum")
    add("STRN", J["spine3"] + 0.02 * up, fwd, ["spine2", "spine3"],
        "xiphoid process: bottom of the sternum")
    scap = np.array([0.5 * J["right_shoulder"][0], J["right_shoulder"][1] - 0.10,
                     J["spine3"][2]])
    add("RBAK", scap, -fwd, ["spine3", "right_collar", "spine2"],
        "right scapula (the set's asymmetry marker)")

    for side, sgn, s in (("L", -1.0, "left"), ("R", 1.0, "right")):
        lat = np.array([sgn, 0.0, 0.0])
        sh, el, wr = J[f"{s}_shoulder"], J[f"{s}_elbow"], J[f"{s}_wrist"]
        upper, fore = el - sh, wr - el
        add(f"{side}SHO", sh + 0.01 * lat, up + 0.3 * lat,
            [f"{s}_collar", f"{s}_shoulder", "spine3"], "acromio-clavicular joint: shoulder top")
        add(f"{side}UPA", sh + 0.5 * upper, _orthogonal(lat - 0.3 * fwd, upper),
            [f"{s}_shoulder"], "upper arm, lateral, half-way shoulder to elbow")
        add(f"{side}ELB", el, _orthogonal(lat - 0.3 * fwd, _unit(upper) + _unit(fore)),
            [f"{s}_shoulder", f"{s}_elbow"], "lateral epicondyle of the humerus")
        add(f"{side}FRM", el + 0.5 * fore, _orthogonal(lat - 0.3 * fwd, fore),
            [f"{s}_elbow"], "forearm, lateral, half-way elbow to wrist")
        # Hand frame from the mesh: finger direction, palm normal (dorsal side faces outwards in
        # anny's A-pose, palms towards the thighs, thumbs forward).
        hand = rest_vertices[skin_ids[dominant[skin_ids] == ix[f"{s}_wrist"]]]
        tip = hand[np.argsort(-np.linalg.norm(hand - wr, axis=1))[:20]].mean(axis=0)
        centred = hand - hand.mean(axis=0)
        normal = np.linalg.svd(centred, full_matrices=False)[2][2]
        dorsal = normal if np.dot(normal, lat + up) > 0 else -normal
        thumb = _orthogonal(fwd, fore)
        add(f"{side}WRA", wr, thumb, [f"{s}_elbow", f"{s}_wrist"],
            "wrist bar, thumb (radial) side")
        add(f"{side}WRB", wr, -thumb, [f"{s}_elbow", f"{s}_wrist"],
            "wrist bar, little-finger (ulnar) side")
        add(f"{side}FIN", wr + 0.45 * (tip - wr), dorsal, [f"{s}_wrist"],
            "back of the hand below the 2nd metacarpal head")

    hip_y = 0.5 * (J["left_hip"][1] + J["right_hip"][1])
    for side, sgn, s in (("L", -1.0, "left"), ("R", 1.0, "right")):
        add(f"{side}ASI", np.array([sgn * 0.11, hip_y + 0.06, J["pelvis"][2]]), fwd,
            ["pelvis", "spine1", f"{s}_hip"], "anterior superior iliac spine")
    for side, sgn, s in (("L", -1.0, "left"), ("R", 1.0, "right")):
        add(f"{side}PSI", np.array([sgn * 0.045, hip_y + 0.07, J["pelvis"][2]]), -fwd,
            ["pelvis", "spine1"], "posterior superior iliac spine")

    for side, sgn, s in (("L", -1.0, "left"), ("R", 1.0, "right")):
        lat = np.array([sgn, 0.0, 0.0])
        hp, kn, an, ball = J[f"{s}_hip"], J[f"{s}_knee"], J[f"{s}_ankle"], J[f"{s}_foot"]
        thigh, shank = kn - hp, an - kn
        add(f"{side}THI", hp + 0.6 * thigh, _orthogonal(lat, thigh), [f"{s}_hip"],
            "thigh, lateral, lower third")
        add(f"{side}KNE", kn, _orthogonal(lat, thigh), [f"{s}_hip", f"{s}_knee"],
            "lateral femoral epicondyle")
        add(f"{side}TIB", kn + 0.6 * shank, _orthogonal(lat, shank), [f"{s}_knee"],
            "shank, lateral, lower third")
        add(f"{side}ANK", an, lat, [f"{s}_knee", f"{s}_ankle"], "lateral malleolus")
        toe_y = 0.035
        add(f"{side}HEE", np.array([an[0], toe_y, an[2]]), -fwd, [f"{s}_ankle"],
            "back of the heel, at the toe marker's height")
        add(f"{side}TOE", np.array([ball[0], toe_y, ball[2] + 0.01]), up,
            [f"{s}_ankle", f"{s}_foot"], "top of the foot over the 2nd metatarsal head")
    return rules


def place_rule(rule: PlacementRule, rest_vertices: np.ndarray, skin_weights: np.ndarray,
               skin_ids: np.ndarray, radius_m: float = 0.012) -> int:
    """The outermost skin vertex near the rule's ray, among vertices bound to its joints.

    Args:
        rest_vertices: (V, 3) metres, rest pose.
        skin_weights: (V, 22).
        skin_ids: (N,) outer-skin vertex ids.
        radius_m: start radius around the ray; doubled until a candidate is found.
    Returns:
        the vertex id.
    """
    cand = skin_ids[np.isin(skin_weights[skin_ids].argmax(axis=1), rule.joints)]
    rel = rest_vertices[cand] - rule.anchor                      # (C, 3)
    along = rel @ rule.direction                                 # (C,)
    perp = np.linalg.norm(rel - along[:, None] * rule.direction, axis=1)
    radius = radius_m
    while radius < 0.2:
        ok = (along > 0) & (perp < radius)
        if ok.any():
            return int(cand[ok][np.argmax(along[ok])])
        radius *= 2
    raise SchemaError(None, f"no skin vertex near the ray of rule {rule.text!r}",
                      where=f"marker {rule.label}")


def build_layouts(body, out_dir: str | Path = LAYOUTS_DIR,
                  offset_m: float = DEFAULT_OFFSET_M) -> list[Path]:
    """Build the shipped layouts on ``body``'s default shape, rest pose (deterministic).

    - ``plug-in-gait.json``: the 39 Vicon Plug-in Gait full-body markers, placed by this module's
      :func:`anatomical_rules` (independent of the studio, so fitting studio sessions with it
      exercises stage I's marker placement for real);
    - ``studio.json``: the synthetic studio's marker set (Plug-in Gait + 14 extras), placed by the
      studio's own rules (``circle_core.studio.markers``) on the default body, so its labels and
      vertices are the studio's.
    """
    import torch

    with torch.no_grad():
        shape = body.default_shape()
        rest_v = body.rest_vertices(shape)[0].double().cpu().numpy()
        rest_j = body.rest_joints(shape)[0].double().cpu().numpy()
    weights = body.skin_weights.double().cpu().numpy()
    skin_ids = np.asarray(getattr(body, "skin_vertex_ids", np.arange(body.num_vertices)))
    written = []
    rules = anatomical_rules(rest_j, rest_v, weights, skin_ids)
    markers = [MarkerSpec(r.label, place_rule(r, rest_v, weights, skin_ids), offset_m, 1.0,
                          r.text) for r in rules]
    layouts = [MarkerLayout("plug-in-gait", body.name, int(body.num_vertices), markers,
                            "Vicon Plug-in Gait full body (39 markers) on anny's default "
                            "topology, from anatomical rules (circle_core.fitting.layout)")]
    from circle_core.studio.markers import MARKER_RULES, place_markers

    placed = place_markers(rest_v, body.faces, weights, rest_j, skin_ids, offset_m=offset_m)
    texts = {r.name: f"studio rule: ray from {'+'.join(n for n, _ in r.origin)} along "
                     f"{tuple(round(x, 2) for x in r.direction)}" for r in MARKER_RULES}
    layouts.append(MarkerLayout(
        "studio", body.name, int(body.num_vertices),
        [MarkerSpec(lab, int(v), offset_m, 1.0, texts.get(lab, ""))
         for lab, v in zip(placed.labels, placed.vertex_ids)],
        "the synthetic studio's marker set (Plug-in Gait + extras), placed by "
        "circle_core.studio.markers on the default body"))
    for layout in layouts:
        written.append(layout.save(Path(out_dir) / f"{layout.name}.json"))
        logger.info("layout %s: %d markers -> %s", layout.name, len(layout), written[-1])
    return written


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m circle_core.fitting.layout",
                                     description="Build the shipped marker layouts from "
                                                 "anatomical rules on the body model's mesh.")
    parser.add_argument("--build", action="store_true", help="(re)write the shipped layouts")
    parser.add_argument("--out", default=str(LAYOUTS_DIR), help="output folder")
    args = parser.parse_args(argv)
    if not args.build:
        parser.print_help()
        return 0
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from circle_core.body import load_body_model

    for p in build_layouts(load_body_model("anny"), args.out):
        print(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["MarkerSpec", "MarkerLayout", "LayoutMatch", "load_layout", "shipped_layouts",
           "normalise_label", "anatomical_rules", "place_rule", "build_layouts", "LAYOUT_FORMAT",
           "DEFAULT_OFFSET_M"]
