"""The README's main job in miniature: simulator demos -> cache -> training -> checkpoint -> evaluation."""

from __future__ import annotations

import json

import pytest

from dspv2.configs import to_dict
from dspv2.policies import Policy
from dspv2.quickstart import QuickstartConfig, run

pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.mark.fault(
    area="first-run",
    item=19,
    fault="a finished quickstart is run again",
    expected="nothing is redone; quickstart.json keeps the real timings of the run that did the work; "
    "the held-out loss the README quotes is printed",
)
def test_quickstart_two_episodes_few_steps(tmp_path, capsys, fault_observed):
    from tests_helpers import tiny_dspv2_config

    cfg = QuickstartConfig(
        out=str(tmp_path / "qs"),
        episodes=2,
        workers=1,
        policy=tiny_dspv2_config(image=28),
        steps=3,
        batch_size=4,
        num_workers=0,
        eval_episodes=1,
        eval_variants=["light"],
        eval_max_steps=10,
        videos=0,
    )
    report = run(cfg)
    qs = tmp_path / "qs"
    assert len(list((qs / "episodes").glob("episode_*.hdf5"))) == 2
    ckpt = qs / "run" / "checkpoints" / "last" / "pretrained"
    policy = Policy.from_pretrained(ckpt)
    assert policy.name == "dspv2" and report["frames"] > 100
    assert set(report["eval"]["stages"]) == {"pick", "place"}
    light = json.loads((qs / "eval-light" / "eval.json").read_text())
    assert light["variant"] == "light" and len(light["episodes"]) == 1
    assert report["eval_variants"]["light"]["stages"]["pick"]["trials"] == 1
    saved = json.loads((qs / "quickstart.json").read_text())
    assert saved["config"]["steps"] == 3
    assert "held-out loss" in capsys.readouterr().out and saved["val_loss"]["step"] == 3
    # running it again finds every stage done: nothing is collected, rebuilt or retrained
    mtimes = {p: p.stat().st_mtime_ns for p in qs.rglob("*.hdf5")} | {
        p: p.stat().st_mtime_ns for p in qs.rglob("*.h5")
    }
    run(cfg)
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes
    again = json.loads((qs / "quickstart.json").read_text())
    stages = ("collect_s", "preprocess_s", "train_s", "eval_s")  # diagnose runs afresh every time
    kept = {k: again["timings_s"][k] for k in stages}
    assert kept == {k: saved["timings_s"][k] for k in stages}, "the skip timings replaced the real ones"
    assert set(again["timings_reused"]) == {"collect_s", "preprocess_s", "train_s", "eval_s"}
    kept = ", ".join(f"{k} {v:.0f}" for k, v in saved["timings_s"].items() if k in stages)
    loss = saved["val_loss"]["val_loss"]
    fault_observed(f"second run redid nothing; timings kept ({kept}); held-out loss {loss:.4f} printed")


def test_two_stage_quickstart_fine_tunes_its_first_run_with_the_label_only_tail(tmp_path):
    """``finetune_steps``: the first run never sees the frames past the release (``drop_tail``), the
    fine-tune starts from its last checkpoint with them as labels only and its own learning rate, and
    the diagnosis and evaluation are of the fine-tuned policy."""
    import yaml

    from tests_helpers import tiny_dspv2_config

    cfg = QuickstartConfig(
        out=str(tmp_path / "qs"),
        episodes=2,
        workers=1,
        after_success_steps=3,
        label_only_tail=3,
        policy=tiny_dspv2_config(image=28),
        steps=2,
        finetune_steps=2,
        finetune_lr=2e-4,
        finetune_warmup_steps=1,
        batch_size=4,
        num_workers=0,
        eval_episodes=1,
        eval_max_steps=5,
        videos=0,
    )
    report = run(cfg)
    qs = tmp_path / "qs"
    first = yaml.safe_load((qs / "run" / "config.yaml").read_text())
    second = yaml.safe_load((qs / "finetune" / "config.yaml").read_text())
    assert (first["dataset"]["drop_tail"], first["dataset"]["label_only_tail"]) == (3, 0)
    assert (second["dataset"]["drop_tail"], second["dataset"]["label_only_tail"]) == (0, 3)
    assert second["init_from"] == str(qs / "run" / "checkpoints" / "000002")
    assert (second["policy"]["optimizer"]["lr"], second["policy"]["optimizer"]["warmup_steps"]) == (2e-4, 1)
    own = to_dict(cfg.policy.optimizer)  # the first run keeps the policy's own schedule
    assert first["policy"]["optimizer"] == own and own["lr"] != 2e-4
    assert second["policy"]["optimizer"] == {**own, "lr": 2e-4, "warmup_steps": 1}
    evaluated = json.loads((qs / "eval" / "eval.json").read_text())
    assert str(qs / "finetune") in evaluated["checkpoint"]
    assert report["timings_s"]["finetune_s"] > 0 and report["val_loss"]["step"] == 2
    with pytest.raises(ValueError, match="label_only_tail=3 exceeds after_success_steps=0"):
        QuickstartConfig(label_only_tail=3, finetune_steps=10)
    with pytest.raises(ValueError, match="finetune_warmup_steps=50 exceeds finetune_steps=10"):
        QuickstartConfig(finetune_steps=10)
