"""``flows.nightly.train_and_evaluate`` calls the train/evaluate flows with arguments their real
signatures accept (no signature filtering), and passes the nightly's settings through."""

from __future__ import annotations

import inspect

import pytest


def test_train_and_evaluate_calls_the_flows_with_their_own_signatures(monkeypatch):
    import flows.evaluate_models as E
    import flows.train_models as TM
    from flows import nightly as N

    calls = []

    def stub(real, result):
        sig = inspect.signature(real.fn)

        def fake(*args, **kwargs):
            # raises TypeError on a keyword the real flow does not declare, or a missing one
            bound = sig.bind(*args, **kwargs)
            calls.append((real.name, bound.arguments))
            return result
        return fake

    monkeypatch.setattr(TM, "train_models", stub(TM.train_models, [{"model": "bps"}]))
    monkeypatch.setattr(E, "evaluate_models", stub(E.evaluate_models, [{"model": "ground_truth"}]))
    cfg = {"data": {"pointnet2": {"iterations": 3}}}
    out = N.train_and_evaluate("/ws", "/ws/dataset", ("random", "scene"), 3, "tcp://127.0.0.1:1", cfg)
    per_split = {"trained": [{"model": "bps"}], "evaluation": [{"model": "ground_truth"}]}
    assert out == {"status": "done", "splits": {"random": per_split, "scene": per_split}}
    assert [c[0] for c in calls] == ["train_models", "evaluate_models"] * 2
    train = calls[0][1]
    assert train == {"workspace": "/ws", "split": "random", "dataset_dir": "/ws/dataset", "config": cfg,
                     "epochs": 3, "dask_address": "tcp://127.0.0.1:1"}
    assert calls[1][1] == {"workspace": "/ws", "split": "random", "dataset_dir": "/ws/dataset"}
    assert calls[2][1]["split"] == "scene"



def test_demo_counts_the_random_split_test_sequences_and_fails_fast_without_any(tmp_path):
    """The demo checks right after the studio that the evaluation will have test sequences."""
    import json

    from circle_core.dataset.assemble import sequence_name
    from circle_core.dataset.splits import SplitConfig, make_splits
    from circle_core.errors import ConfigError
    from flows.demo import check_test_sequences, random_split_test_count

    rows = []
    for s in range(2):
        raw = tmp_path / f"s{s:03d}"
        (raw / "vr").mkdir(parents=True)
        (raw / "session.json").write_text(json.dumps({"session_id": f"s{s:03d}"}))
        for c in range(12):
            kind = "reaching" if c % 2 == 0 else "transition"
            log = {"clip_id": f"c{c:03d}_{kind}", "kind": kind, "scene": "kitchen", "task": f"kitchen.{c}"}
            (raw / "vr" / f"{log['clip_id']}.json").write_text(json.dumps(log))
            if kind == "reaching":
                rows.append({"sequence_name": sequence_name({**log, "session_id": f"s{s:03d}"}),
                             "task": log["task"], "scene": "kitchen"})
    expected = len(make_splits(rows, SplitConfig())["random"]["test"])
    assert expected == 2 and random_split_test_count(tmp_path) == (expected, 12)
    check_test_sequences(tmp_path, seed=0)
    for p in tmp_path.glob("*/vr/*reaching.json"):  # keep only training ones: nothing to evaluate
        log = json.loads(p.read_text())
        name = sequence_name({**log, "session_id": p.parents[1].name})
        if name in make_splits(rows, SplitConfig())["random"]["test"]:
            p.unlink()
    assert random_split_test_count(tmp_path)[0] == 0
    with pytest.raises(ConfigError, match="--seed"):
        check_test_sequences(tmp_path, seed=0)
