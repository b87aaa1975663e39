from dataclasses import dataclass, field
from typing import Literal

import pytest

from dspv2.configs import (
    ChoiceRegistry,
    ConfigError,
    from_dict,
    load_config,
    parse_overrides,
    save_config,
    to_dict,
)
from dspv2.embodiment import Embodiment


@dataclass
class Optim:
    lr: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.999)

    def __post_init__(self):
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")


@dataclass
class Head(ChoiceRegistry):
    width: int = 8


@Head.register("dense")
@dataclass
class DenseHead(Head):
    levels: int = 4


@Head.register("diffusion")
@dataclass
class DiffusionHead(Head):
    steps: int = 10


@dataclass
class Run:
    name: str = "run"
    steps: int = 10
    mode: Literal["a", "b"] = "a"
    optim: Optim = field(default_factory=Optim)
    head: Head = field(default_factory=DenseHead)
    tags: list[str] = field(default_factory=list)
    embodiment: Embodiment | None = None


def test_roundtrip_and_registry(tmp_path):
    cfg = Run(head=DiffusionHead(steps=3))
    data = to_dict(cfg)
    assert data["head"] == {"type": "diffusion", "width": 8, "steps": 3}
    assert from_dict(Run, data) == cfg
    save_config(cfg, tmp_path / "c.yaml")
    assert load_config(Run, tmp_path / "c.yaml") == cfg


def test_dotted_overrides_win_over_file(tmp_path):
    (tmp_path / "c.yaml").write_text("steps: 5\noptim:\n  lr: 0.1\nhead:\n  type: dense\n  levels: 2\n")
    cfg = load_config(
        Run, tmp_path / "c.yaml", ["optim.lr=0.5", "--head.levels=7", "tags=[x, y]", "embodiment=s1"]
    )
    assert cfg.steps == 5 and cfg.optim.lr == 0.5 and cfg.head.levels == 7 and cfg.tags == ["x", "y"]
    assert cfg.embodiment is not None and cfg.embodiment.dim == 33
    # switching the registry type drops the old subtree instead of mixing fields
    cfg2 = load_config(Run, tmp_path / "c.yaml", ["head.type=diffusion"])
    assert isinstance(cfg2.head, DiffusionHead)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["optim.lrr=1"], r"Run.optim: unknown config field\(s\) \['lrr'\]"),
        (["steps=ten"], r"Run.steps: expected an integer"),
        (["mode=c"], r"Run.mode: 'c' is not one of \['a', 'b'\]"),
        (["optim.lr=-1"], r"Run.optim: lr must be > 0"),
        (["head.type=unet"], r"unknown Head type 'unet'"),
        (["optim.betas=[1]"], r"Run.optim.betas: expected 2 values"),
        (["embodiment=r9"], r"Run.embodiment"),
        (["steps"], r"must look like key.sub=value"),
    ],
)
def test_bad_values_name_the_key(overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_config(Run, None, overrides)


def test_parse_overrides_types():
    assert parse_overrides(["a.b=3", "a.c=0.5", "d=true", "e=null", "f=hello"]) == {
        "a": {"b": 3, "c": 0.5},
        "d": True,
        "e": None,
        "f": "hello",
    }


def test_bad_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(Run, tmp_path / "missing.yaml")
    (tmp_path / "bad.yaml").write_text("steps: [unclosed\n")
    with pytest.raises(ConfigError, match="bad.yaml: cannot parse"):
        load_config(Run, tmp_path / "bad.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_config(Run, tmp_path / "list.yaml")


@dataclass
class Method(ChoiceRegistry):
    optim: Optim = field(default_factory=Optim)


@Method.register("tuned")
@dataclass
class TunedMethod(Method):
    optim: Optim = field(default_factory=lambda: Optim(lr=0.3, betas=(0.5, 0.6)))


@dataclass
class Experiment:
    method: Method = field(default_factory=TunedMethod)


def test_partial_nested_mapping_refines_the_field_default():
    cfg = load_config(Experiment, None, ["method.optim.lr=0.01"])
    assert cfg.method.optim.lr == 0.01 and cfg.method.optim.betas == (0.5, 0.6), "kept the method's betas"
    cfg = from_dict(Experiment, {"method": {"type": "tuned", "optim": {"betas": [0.1, 0.2]}}})
    assert cfg.method.optim.lr == 0.3
