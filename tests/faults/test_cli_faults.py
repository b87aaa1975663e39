"""Faults at the command line: bad configs, unwritable or missing folders, bad names, busy ports."""

from __future__ import annotations

import socket
import subprocess
import sys

import pytest
from fault_helpers import assert_one_line_error, cli, env, on_small_disk, run

from dspv2.configs import ConfigError, load_config


def _train_config():
    from dspv2.training.config import TrainConfig

    return TrainConfig


# ------------------------------------------------------------------------------------ item 16


@pytest.mark.fault(
    area="configs",
    item=16,
    fault="`dataset=foo`, `policy.type=nope`, `dataset.image_augmentation=5` given to `train`",
    expected="a ConfigError that names the key (not a raw ValueError/TypeError)",
)
@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("dataset=foo", "TrainConfig.dataset"),
        ("policy.type=nope", "TrainConfig.policy.type"),
        ("dataset.image_augmentation=5", "TrainConfig.dataset.image_augmentation"),
    ],
)
def test_config_errors_name_the_key(override, key, fault_observed):
    with pytest.raises(ConfigError) as err:
        load_config(_train_config(), None, [override])
    assert str(err.value).startswith(key), str(err.value)
    fault_observed(f"ConfigError: `{str(err.value)}`")


@pytest.mark.fault(
    area="configs",
    item=16,
    fault="`policy.optimizer.lr=1e-3` on the command line, `lr: 5e-4` and `policy: dspv2` in a YAML file",
    expected="the numbers are read as numbers (YAML 1.1 reads 1e-3 as a string) and `policy: dspv2` "
    "as the method's name",
)
def test_numbers_as_people_type_them(tmp_path, fault_observed):
    cfg = load_config(_train_config(), None, ["policy.optimizer.lr=1e-3", "ema.decay=9.99e-1"])
    assert cfg.policy.optimizer.lr == 1e-3 and cfg.ema.decay == 0.999
    path = tmp_path / "train.yaml"
    path.write_text("policy: dspv2\noptimizer: {lr: 5e-4, betas: [0.9, 0.95]}\n")
    cfg = load_config(_train_config(), path)
    assert cfg.policy.type_name == "dspv2" and cfg.optimizer.lr == 5e-4
    with pytest.raises(ConfigError, match="TrainConfig.steps: expected an integer"):
        load_config(_train_config(), None, ["steps=1e3x"])
    fault_observed("1e-3, 9.99e-1 and 5e-4 read as floats; `policy: dspv2` as {type: dspv2}")


# ------------------------------------------------------------------------------------ item 17


@pytest.mark.fault(
    area="configs",
    item=17,
    fault="`dspv2 collect --out` a read-only folder",
    expected="one line on stderr naming the folder, non-zero exit, no traceback",
)
def test_read_only_output(tmp_path, fault_observed):
    ro = tmp_path / "ro"
    cmd = cli("collect", "--task", "PickAndPlace", "--episodes", "1", "--image-size", "16")
    proc = on_small_disk(ro, 1024, [*cmd, "--out", str(ro / "episodes")], readonly=True)
    line = assert_one_line_error(proc, "Read-only file system", str(ro))
    fault_observed(f"exit {proc.returncode}: `{line}`")


@pytest.mark.fault(
    area="configs",
    item=17,
    fault="`dspv2 train` with a cache folder that does not exist",
    expected="one line naming the folder and how to build it; non-zero exit; no run folder left behind",
)
def test_missing_cache(tmp_path, fault_observed):
    cmd = cli("train", "--config", "configs/train/small_cpu.yaml", f"dataset.cache_dir={tmp_path / 'nope'}")
    proc = run([*cmd, f"output_dir={tmp_path / 'runs'}"])
    line = assert_one_line_error(proc, str(tmp_path / "nope"), "dspv2 preprocess")
    assert not (tmp_path / "runs").exists()
    debug = run([*cmd, f"output_dir={tmp_path / 'runs'}", "--debug"])
    assert "Traceback" in debug.stderr  # --debug shows where
    fault_observed(f"exit {proc.returncode}: `{line}`; --debug prints the traceback")


@pytest.mark.fault(
    area="configs",
    item=17,
    fault="`dspv2 eval --task Juggle` and `--variant nope`",
    expected="one line naming the task or variant and the valid ones; non-zero exit; no traceback",
)
def test_bad_eval_task_and_variant(tmp_path, fault_observed):
    from tests_helpers import tiny_dspv2_policy

    tiny_dspv2_policy(image=28).save_pretrained(tmp_path / "ckpt")
    base = cli("eval", "--checkpoint", str(tmp_path / "ckpt"), "--out", str(tmp_path / "e"))
    bad_task = run([*base, "--task", "Juggle"])
    line = assert_one_line_error(bad_task, "Juggle", "PickAndPlace")
    bad_variant = run([*base, "--task", "PickAndPlace", "--variant", "nope"])
    line2 = assert_one_line_error(bad_variant, "nope", "light")
    fault_observed(f"`{line}`; `{line2}`")


@pytest.mark.fault(
    area="configs",
    item=17,
    fault="`dspv2 serve --port` a port another process listens on",
    expected="one line saying the address is in use; non-zero exit; no traceback",
)
def test_port_in_use(tmp_path, fault_observed):
    from tests_helpers import tiny_dspv2_policy

    tiny_dspv2_policy(image=28).save_pretrained(tmp_path / "ckpt")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        cmd = cli("serve", "--checkpoint", str(tmp_path / "ckpt"), "--host", "127.0.0.1", "--port", str(port))
        proc = run([*cmd, "--device", "cpu"], timeout=120)
    line = assert_one_line_error(proc, "address already in use")
    fault_observed(f"exit {proc.returncode}: `{line}`")


# ------------------------------------------------------------------------------------ item 21


COMMANDS = list(__import__("dspv2.cli", fromlist=["COMMANDS"]).COMMANDS)
TORCH_FREE_HELP = ["import", "export", "train", "eval", "compare", "report", "serve"]


@pytest.mark.fault(
    area="first-run",
    item=21,
    fault="`dspv2 --help` and `dspv2 <command> --help` for every command",
    expected="no command imports transformers for its help; `dspv2`, import, export, train, eval, "
    "compare, report and serve not even torch",
)
def test_help_imports_nothing_heavy(fault_observed):
    code = (
        "import sys, contextlib, io\n"
        "from dspv2.cli import main\n"
        "seen = {}\n"
        "for command in sys.argv[1:]:\n"
        "    argv = [] if command == 'dspv2' else [command]\n"
        "    with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
        "        main([*argv, '--help'])\n"
        "    seen[command] = [m for m in ('torch', 'transformers') if m in sys.modules]\n"
        "print(seen)\n"
    )
    light = ["dspv2", *TORCH_FREE_HELP]  # in one process: none of them may import torch
    groups = [light] + [[c] for c in COMMANDS if c not in TORCH_FREE_HELP]
    imported: dict[str, list[str]] = {}
    for group in groups:
        proc = subprocess.run(
            [sys.executable, "-c", code, *group], capture_output=True, text=True, env=env(), timeout=300
        )
        assert proc.returncode == 0, proc.stderr[-2000:]
        imported.update(eval(proc.stdout.strip().splitlines()[-1]))
    assert all("transformers" not in v for v in imported.values()), imported
    assert not [c for c in light if imported[c]], imported
    heavy = {c: v for c, v in imported.items() if v}
    fault_observed(f"no transformers anywhere; torch only for {sorted(heavy)} (their configs need it)")


@pytest.mark.fault(
    area="first-run",
    item=21,
    fault="a policy with the sparse encoder runs its first forward pass (every train/eval/serve start)",
    expected="no torch FX deprecation notice on stderr",
)
def test_no_fx_notice_at_start(fault_observed):
    code = (
        "import torch\n"
        "from tests_helpers import tiny_dspv2_policy\n"
        "from dspv2.sim.env import make_env\n"
        "from dspv2.observation import ObservationProcessor\n"
        "p = tiny_dspv2_policy(image=28)\n"
        "env = make_env('PickAndPlace', image_size=28)\n"
        "obs, _ = env.reset(seed=0)\n"
        "p.select_action(ObservationProcessor(p.config.observation, 'cpu')(obs))\n"
        "env.close()\n"
        "print('ok')\n"
    )
    proc = run([sys.executable, "-c", code], timeout=300)
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr[-2000:]
    assert "is_fx_tracing" not in proc.stderr, proc.stderr[-1000:]
    fault_observed("stderr clean" if not proc.stderr.strip() else f"stderr: {proc.stderr.strip()}")


@pytest.mark.fault(
    area="first-run",
    item=21,
    fault="a client connects to `dspv2 serve`, gets the metadata and drops the connection without a "
    "close frame (network loss, killed process)",
    expected="one info line naming the client; no traceback in the log; the server keeps serving",
)
def test_client_disconnect_logs_no_traceback(tmp_path, caplog, fault_observed):
    import asyncio
    import contextlib
    import logging
    import threading

    from websockets.sync.client import connect

    from dspv2.serving.client import PolicyClient
    from dspv2.serving.server import PolicyRuntime, serve
    from tests_helpers import tiny_dspv2_policy

    tiny_dspv2_policy(image=28).save_pretrained(tmp_path / "ckpt")
    runtime = PolicyRuntime(tmp_path / "ckpt")
    ready, loop = threading.Event(), asyncio.new_event_loop()

    async def main():
        with contextlib.suppress(asyncio.CancelledError):
            await serve(runtime, "127.0.0.1", 0, ready)

    task = loop.create_task(main())
    thread = threading.Thread(target=loop.run_until_complete, args=(task,), daemon=True)
    with caplog.at_level(logging.INFO):
        thread.start()
        assert ready.wait(30)
        ws = connect(f"ws://127.0.0.1:{ready.port}")
        ws.recv()  # the metadata
        ws.socket.shutdown(socket.SHUT_RDWR)  # gone without a closing handshake
        ws.socket.close()
        with PolicyClient(f"ws://127.0.0.1:{ready.port}") as client:  # still serving
            assert client.metadata["policy"] == "dspv2"
        loop.call_soon_threadsafe(task.cancel)
        thread.join(10)
    tracebacks = [r for r in caplog.records if r.exc_info]
    assert not tracebacks, [r.getMessage() for r in tracebacks]
    lines = [r.getMessage() for r in caplog.records if "disconnected" in r.getMessage()]
    assert lines, [r.getMessage() for r in caplog.records]
    fault_observed(f"log: `{lines[0]}`; no traceback; the next client was served")


# ------------------------------------------------------------------------------------ item 22


@pytest.mark.fault(
    area="first-run",
    item=22,
    fault="docs, docstrings and `--help` texts that cite 'DESIGN §…' (a file not in the repository)",
    expected="no such reference anywhere in src/, docs/, README.md or configs/",
)
def test_docs_do_not_cite_a_missing_design_file(fault_observed):
    from fault_helpers import SRC

    root = SRC.parent
    docs = [p for p in (root / "docs").glob("*.md") if p.name != "reliability.md"]  # quotes this row
    files = [root / "README.md", *docs, *(root / "configs").rglob("*.yaml")]
    files += list((root / "src").rglob("*.py"))
    cited = [str(f.relative_to(root)) for f in files if f.is_file() and "DESIGN" in f.read_text()]
    assert not cited, cited
    fault_observed(f"none of {len(files)} files cites DESIGN")
