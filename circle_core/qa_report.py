"""The per-session QA report: one self-contained HTML page a person reads in a browser.

A table of clips with verdicts and reasons, then per clip: the joint acceleration and angular
velocity profiles with the session thresholds, the sync correlation curve, the fit error over time,
and the preview picture when one was rendered. Plots are matplotlib PNGs embedded as data URIs, so
the page is one file with no scripts and no network access.
"""

from __future__ import annotations

import base64
import html
import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from circle_core.atomic import write_text

_COLOURS = {"pass": "#1a7f37", "inspect": "#9a6700", "discard": "#cf222e"}


@dataclass
class ClipReport:
    """What the report shows of one clip. Profiles are per frame at the clip's rate."""
    clip_id: str
    kind: str
    verdict: str
    reasons: list[str]
    checks: dict = field(default_factory=dict)
    rate_hz: float = 120.0
    acc_profile: np.ndarray | None = None       # (F-2,) m/s², max over joints
    angvel_profile: np.ndarray | None = None    # (F-1,) rad/s, max over joints
    sync_lags_ms: np.ndarray | None = None      # (L,)
    sync_curve: np.ndarray | None = None        # (L,) normalised correlation
    sync_offset_ms: float | None = None
    fit_error_mm: np.ndarray | None = None      # (F,)
    preview_png: Path | None = None


def _fig_to_data_uri(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _plots(c: ClipReport) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = []
    thr = c.checks.get("thresholds", {})
    if c.acc_profile is not None and len(c.acc_profile):
        panels.append(("joint acceleration (m/s²)", c.acc_profile, thr.get("max_acc_m_s2"), None))
    if c.angvel_profile is not None and len(c.angvel_profile):
        panels.append(("local angular velocity (rad/s)", c.angvel_profile, thr.get("max_angvel_rad_s"), None))
    if c.sync_curve is not None and len(c.sync_curve):
        panels.append(("sync correlation vs offset (ms)", c.sync_curve, None, c.sync_lags_ms))
    if c.fit_error_mm is not None and len(c.fit_error_mm):
        panels.append(("fit marker error (mm)", c.fit_error_mm, None, None))
    if not panels:
        return ""
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 2.4), squeeze=False)
    for ax, (title, y, threshold, x) in zip(axes[0], panels):
        xs = np.asarray(x) if x is not None else np.arange(len(y)) / c.rate_hz
        ax.plot(xs, y, lw=0.9)
        if threshold is not None:
            ax.axhline(threshold, color="#cf222e", ls="--", lw=0.9, label="threshold")
            ax.legend(fontsize=7)
        if x is not None and c.sync_offset_ms is not None:
            ax.axvline(c.sync_offset_ms, color="#1a7f37", ls=":", lw=0.9)
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("ms" if x is not None else "s", fontsize=7)
        ax.tick_params(labelsize=7)
    return f'<img alt="plots of {html.escape(c.clip_id)}" src="{_fig_to_data_uri(fig)}">'


def render_report(session_id: str, clips: list[ClipReport], summary: dict | None = None) -> str:
    """The report's HTML text."""
    counts = {v: sum(1 for c in clips if c.verdict == v) for v in ("pass", "inspect", "discard")}
    rows = []
    for c in clips:
        reasons = "<br>".join(html.escape(r) for r in c.reasons) or "—"
        rows.append(f'<tr><td><a href="#{html.escape(c.clip_id)}">{html.escape(c.clip_id)}</a></td>'
                    f"<td>{html.escape(c.kind)}</td>"
                    f'<td style="color:{_COLOURS.get(c.verdict, "#000")}"><b>{c.verdict}</b></td>'
                    f"<td>{reasons}</td></tr>")
    sections = []
    for c in clips:
        img = ""
        if c.preview_png is not None and Path(c.preview_png).exists():
            b64 = base64.b64encode(Path(c.preview_png).read_bytes()).decode()
            img = f'<img class="preview" alt="preview" src="data:image/png;base64,{b64}">'
        checks = {k: v for k, v in c.checks.items() if k != "thresholds" and not isinstance(v, list)}
        facts = ", ".join(f"{html.escape(str(k))}={v:.3g}" if isinstance(v, float) else
                          f"{html.escape(str(k))}={html.escape(str(v))}" for k, v in sorted(checks.items()))
        sections.append(f'<section id="{html.escape(c.clip_id)}"><h3>{html.escape(c.clip_id)} '
                        f'<span style="color:{_COLOURS.get(c.verdict, "#000")}">{c.verdict}</span></h3>'
                        f"<p class=facts>{facts}</p>{_plots(c)}{img}</section>")
    extra = "".join(f"<li>{html.escape(str(k))}: {html.escape(str(v))}</li>"
                    for k, v in (summary or {}).items())
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>QA report {html.escape(session_id)}</title>
<style>
body {{ font-family: sans-serif; margin: 2em; color: #1f2328; }}
table {{ border-collapse: collapse; }} td, th {{ border: 1px solid #d0d7de; padding: 4px 8px; font-size: 13px; }}
th {{ background: #f6f8fa; }} section {{ margin-top: 1.5em; border-top: 1px solid #d0d7de; }}
.facts {{ font-size: 12px; color: #57606a; }} img {{ max-width: 100%; }} .preview {{ display: block; max-height: 240px; }}
</style></head><body>
<h1>QA report — session {html.escape(session_id)}</h1>
<p>{len(clips)} clips: <b style="color:{_COLOURS['pass']}">{counts['pass']} pass</b>,
<b style="color:{_COLOURS['inspect']}">{counts['inspect']} inspect</b>,
<b style="color:{_COLOURS['discard']}">{counts['discard']} discard</b>.</p>
<ul>{extra}</ul>
<table><thead><tr><th>clip</th><th>kind</th><th>verdict</th><th>reasons</th></tr></thead>
<tbody>{''.join(rows)}</tbody></table>
{''.join(sections)}
</body></html>
"""


def write_report(path: Path, session_id: str, clips: list[ClipReport], summary: dict | None = None) -> Path:
    return write_text(path, render_report(session_id, clips, summary))
