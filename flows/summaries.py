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


def print_demo_summary(result, console) -> None:
    """What the demo did, the evaluation table(s), and where to look."""
    n = result.nightly
    for s in n.get("processed", []):
        console.print(f"session {s['session_id']}: {s['clips']} clips — {s['pass']} pass, {s['inspect']} inspect, "
                      f"{s['discard']} discard" + (f"; quarantined {s['quarantined']}" if s.get("quarantined") else ""))
    ds = n.get("dataset", {})
    console.print(f"dataset: {ds.get('in_dataset', 0)} clips in {ds.get('dataset_dir', '?')}")
    training = n.get("training", {})
    if training.get("status") == "done":
        from circle_core.evaluation.metrics import format_table

        for split, r in training["splits"].items():
            rows = r.get("evaluation") or []
            if rows:
                console.print(f"\n[bold]Evaluation, {split} split[/bold] (a smoke-sized training run)")
                console.print(format_table(rows), markup=False, highlight=False)
    else:
        console.print(f"training: {training.get('status')} {training.get('reason', '')}")
    console.print(f"\nfinished in {result.seconds / 60:.1f} min")
    if result.prefect_ui:
        console.print(f"Prefect UI: {result.prefect_ui}   (flow runs: process_session, build_dataset, nightly, ...)")
    if result.mlflow_ui:
        console.print(f"MLflow UI:  {result.mlflow_ui}   (experiments per split, a run per model)")
    if result.prefect_ui or result.mlflow_ui:
        console.print(f"stop the servers with: circle services down --workspace {result.workspace}")
