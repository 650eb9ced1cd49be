"""The pipeline wiring: dvc.yaml, the stage scripts and their shared main."""

import re
import subprocess
import sys

import pytest
import yaml

from pidt.config import Params
from pidt.stage import stage_main

SCRIPT_RE = re.compile(r"^python stages/(?P<script>[A-Za-z0-9_]+\.py)(\s|$)")


def stage_commands(dvc_yaml):
    """(stage name, command) pairs, including `foreach`/`matrix` templates."""
    for name, stage in (dvc_yaml.get("stages") or {}).items():
        body = stage.get("do", stage)
        cmds = body["cmd"]
        for cmd in [cmds] if isinstance(cmds, str) else cmds:
            yield name, cmd


@pytest.fixture(scope="module")
def dvc_yaml(repo_root):
    data = yaml.safe_load((repo_root / "dvc.yaml").read_text())
    assert isinstance(data, dict), "dvc.yaml must be a mapping"
    assert isinstance(data.get("stages"), dict), "dvc.yaml needs a `stages:` mapping"
    return data


def test_every_stage_runs_an_existing_script(repo_root, dvc_yaml):
    for name, cmd in stage_commands(dvc_yaml):
        m = SCRIPT_RE.match(cmd)
        assert m, f"stage {name}: cmd should be `python stages/<name>.py ...`, got {cmd!r}"
        assert (repo_root / "stages" / m["script"]).is_file(), f"stage {name}: {m['script']} missing"


def test_dvc_accepts_the_pipeline(repo_root):
    # DVC's own schema check, without running anything.
    result = subprocess.run(
        [sys.executable, "-m", "dvc", "stage", "list"],
        cwd=repo_root,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr


def test_every_stage_script_has_help(repo_root):
    for script in sorted((repo_root / "stages").glob("*.py")):
        result = subprocess.run(
            [sys.executable, str(script), "--help"],
            cwd=repo_root,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert result.returncode == 0, f"{script.name} --help failed:\n{result.stderr}"
        assert "--params" in result.stdout, f"{script.name} does not use stage_main"


def test_stage_main_loads_params_and_runs(tmp_path):
    params_file = tmp_path / "p.yaml"
    params_file.write_text("synth: {seed: 7}\n")
    seen = {}

    def run(params, args):
        seen["params"], seen["extra"] = params, args.extra

    code = stage_main(
        "test stage",
        run,
        add_arguments=lambda p: p.add_argument("--extra", type=int, default=0),
        argv=["--params", str(params_file), "--extra", "3"],
    )
    assert code == 0
    assert isinstance(seen["params"], Params) and seen["params"].synth.seed == 7
    assert seen["extra"] == 3


def test_stage_main_bad_params_exit_2_naming_key(tmp_path, capsys):
    params_file = tmp_path / "p.yaml"
    params_file.write_text("reward: {overlpa: 1}\n")
    with pytest.raises(SystemExit) as exc:
        stage_main("test", lambda p, a: pytest.fail("must not run"), argv=["--params", str(params_file)])
    assert exc.value.code == 2
    assert "reward.overlpa" in capsys.readouterr().err


def test_stage_main_missing_params_file(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        stage_main("test", lambda p, a: None, argv=["--params", str(tmp_path / "nope.yaml")])
    assert exc.value.code == 2
    assert "nope.yaml" in capsys.readouterr().err


def test_evaluate_policies_flag_names_what_is_wrong_before_any_work(repo_root, tmp_path, capsys):
    """`stages/evaluate.py --policies` only with --womd (the stage's own metrics hold every
    policy), and a name the run has not is refused before the files are read: here they do
    not exist, so reaching the extraction would be another error."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("evaluate_stage", repo_root / "stages" / "evaluate.py")
    stage = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(stage)
    params = ["--params", str(repo_root / "params.yaml")]
    cases = ((["--policies", "pidt"], "error: --policies needs --womd"),
             (["--womd", str(tmp_path / "none-*.tfrecord"), "--policies", "pidt, dtt"],
              "error: --policies: no policy dtt: this run has log_expert, constant_velocity, bc, dt, pidt"))
    for extra, message in cases:
        with pytest.raises(SystemExit) as exc:
            stage_main(stage.__doc__, stage.run, add_arguments=stage.add_arguments, argv=params + extra)
        assert exc.value.code == 1
        assert message in capsys.readouterr().err, extra
