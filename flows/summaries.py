"""Rich summaries the CLI prints after a stage."""

from __future__ import annotations

from rich.table import Table


def print_plan_summary(plan, console) -> None:
    """Sequences per scene, rejected draws, and the transition overhead sorted vs unsorted."""
    s = plan.summary()
    t = Table(title=f"plan: {s['sequences']} sequences, {s['tasks']} tasks, {s['scenes']} scenes")
    t.add_column("scene")
    t.add_column("sequences", justify="right")
    for scene, n in sorted(s["per_scene"].items()):
        t.add_row(scene, str(n))
    console.print(t)
    if s["rejected"]:
        console.print("rejected goal draws: " + ", ".join(f"{k} {v}" for k, v in s["rejected"].items()))
    if s["unfilled"]:
        console.print(f"[yellow]tasks not filled: {s['unfilled']}")
    o, u = plan.overhead_sorted, plan.overhead_unsorted
    saved = 100.0 * (1 - o.total_s / u.total_s) if u.total_s else 0.0
    console.print(f"transition overhead: sorted {o.total_s / 60:.1f} min ({o.scene_resets} scene resets, "
                  f"{o.task_changes} task changes) vs unsorted {u.total_s / 60:.1f} min "
                  f"({u.scene_resets} resets, {u.task_changes} changes): {saved:.0f} % saved")
