"""``dspv2 compare`` end to end on a toy budget: two methods, one task, original + variants."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from dspv2.evaluation.compare import (
    CompareConfig,
    FinetuneStage,
    cache_settings,
    policy_preset,
    recorded_episodes,
    run_compare,
)

pytestmark = pytest.mark.usefixtures("single_thread")


def test_presets_and_shared_caches():
    a = policy_preset("dspv2", "small", [])
    b = policy_preset("dspv2_diffusion", "small", ["head.diffusion.num_inference_steps=4"])
    assert b.head.diffusion.num_inference_steps == 4
    assert cache_settings(a) == cache_settings(b), "the DSPv2 encoders share one cache"
    assert cache_settings(policy_preset("dp", "small", []))["pointcloud"] is None
    with pytest.raises(KeyError, match="unknown policy"):
        policy_preset("act", "small", [])
    with pytest.raises(ValueError, match="policy_overrides: unknown policy 'dp33'"):
        CompareConfig(policies=["dp"], policy_overrides={"dp33": []})
    with pytest.raises(ValueError, match="finetune: unknown policy 'dsp'"):
        CompareConfig(policies=["dp"], finetune={"dsp": FinetuneStage()})
    with pytest.raises(ValueError, match="policies: unknown policy 'act'"):
        CompareConfig(policies=["act"])
    # a config that states the whole table runs a subset of it
    subset = CompareConfig(policies=["dp"], finetune={"dspv2": FinetuneStage()})
    assert subset.policies == ["dp"] and "dspv2" in subset.finetune
    with pytest.raises(ValueError, match="share"):
        FinetuneStage(share=1.0)


def test_compare_two_methods_writes_the_paper_table(tmp_path):
    cfg = CompareConfig(
        tasks=["PickAndPlace"],
        policies=["dspv2", "dp"],
        variants={"PickAndPlace": ["light"]},
        policy_overrides={
            "dp": ["n_action_steps=4", "unet.down_dims=[32,64]", "diffusion.num_inference_steps=2"]
        },
        out=str(tmp_path / "cmp"),
        demos=2,
        workers=1,
        steps=2,
        batch_size=2,
        num_workers=0,
        eval_episodes=1,
        eval_max_steps=6,
        videos=0,
        train_minutes=0.02,  # the same (tiny) training time for both methods, not the same steps
        calibration_steps=4,
        label_only_tail=1,
        finetune={"dspv2": FinetuneStage(share=0.5, lr=1e-4, warmup_steps=0)},  # DSPv2's two stages
        train_overrides={"dspv2": ["dataset.stats_range_floor=0.02"]},
    )
    results = run_compare(cfg)
    md = (tmp_path / "cmp" / "comparison.md").read_text()
    assert "## Original setting" in md and "## Generalization (original → generalized)" in md
    assert "| dspv2 |" in md and "| dp |" in md and "PickAndPlace light pick (%)" in md
    saved = json.loads((tmp_path / "cmp" / "comparison.json").read_text())
    runs = saved["tasks"]["PickAndPlace"]
    assert set(runs) == {"dspv2", "dp"} and runs["dp"]["cache"] != runs["dspv2"]["cache"]
    assert set(runs["dspv2"]["evals"]) == {"original", "light"}
    assert results["tasks"]["PickAndPlace"]["dp"]["evals"]["light"]["stages"]["pick"]["trials"] == 1
    for name, run in runs.items():  # each method got the steps its measured step time allows
        budget = run["budget"]
        assert budget["step_s"] > 0 and run["steps"] == budget["steps"] == max(1, int(1.2 / budget["step_s"]))
        for stage in run["stages"]:
            state = json.loads(
                (Path(stage["run"]) / "checkpoints" / "last" / "training_state" / "state.json").read_text()
            )
            assert state["step"] == stage["steps"], name
        assert run["execution"] == "ensemble"
    assert len(runs["dp"]["stages"]) == 1 and runs["dp"]["run"].endswith("dp-small")
    assert runs["dspv2"]["run"].endswith("dspv2-small-finetune"), "the fine-tuned policy is evaluated"
    first, second = (
        yaml.safe_load((Path(s["run"]) / "config.yaml").read_text()) for s in runs["dspv2"]["stages"]
    )
    assert (first["dataset"]["drop_tail"], first["dataset"]["label_only_tail"]) == (1, 0)
    assert (second["dataset"]["drop_tail"], second["dataset"]["label_only_tail"]) == (0, 1)
    assert second["policy"]["optimizer"]["lr"] == 1e-4 and second["init_from"].endswith(
        "dspv2-small/checkpoints/last"
    )
    assert first["dataset"]["stats_range_floor"] == 0.02
    # a later campaign can train on these recorded demonstrations instead of collecting its own
    recorded = tmp_path / "cmp" / "PickAndPlace" / "episodes"
    linked = recorded_episodes(recorded, "PickAndPlace", 2, tmp_path / "again" / "episodes")
    assert sorted(p.name for p in linked.iterdir()) == sorted(p.name for p in recorded.iterdir())
    assert all(p.is_symlink() for p in linked.iterdir())
    with pytest.raises(ValueError, match="holds 2 episode files, the campaign needs 3"):
        recorded_episodes(recorded, "PickAndPlace", 3, tmp_path / "x")
    with pytest.raises(ValueError, match="not Sort"):
        recorded_episodes(recorded, "Sort", 2, tmp_path / "y")
    with pytest.raises(ValueError, match="eval_workers"):
        CompareConfig(eval_workers=0)


def test_compare_config_states_the_cpu_recipe_for_dspv2():
    """configs/compare/pick_and_place_cpu.yaml trains DSPv2 as the CPU benchmark recipe trains it:
    with the recipe's 7000 steps its two runs are the quickstart's two runs (policy, dataset,
    optimizer, seed, sizes), paths and logging aside."""
    from dspv2.configs import load_config, to_dict
    from dspv2.evaluation.compare import finetune_stages, method_train_config
    from dspv2.quickstart import QuickstartConfig, finetune_config, train_config

    cfg = load_config(CompareConfig, "configs/compare/pick_and_place_cpu.yaml", ["steps=7000"])
    assert cfg.train_minutes == 40 and cfg.demos == 200 and cfg.eval_episodes == 50
    assert cfg.after_success_steps == cfg.label_only_tail == 8 and cfg.execution == "ensemble"
    pcfg = policy_preset("dspv2", "small", cfg.policy_overrides["dspv2"])
    tcfg = method_train_config(cfg, "dspv2", pcfg, Path("/c/cache"), Path("/c"))
    first, second = finetune_stages(tcfg, cfg.finetune["dspv2"], Path("/c"))
    recipe = load_config(QuickstartConfig, "configs/quickstart/cpu_benchmark_two_stage.yaml")
    theirs = [train_config(recipe), finetune_config(recipe, "/c/dspv2-small/checkpoints/last")]
    paths = ("output_dir", "run_name", "save_freq", "val_freq", "log_freq", "progress", "init_from")
    for ours, ref in zip((first, second), theirs):
        a, b = to_dict(ours), to_dict(ref)
        a["dataset"].pop("cache_dir"), b["dataset"].pop("cache_dir")
        assert {k: v for k, v in a.items() if k not in paths} == {
            k: v for k, v in b.items() if k not in paths
        }
    assert (first.steps, second.steps) == (6000, 1000) and second.init_from == theirs[1].init_from
