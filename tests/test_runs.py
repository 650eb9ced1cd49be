"""Run fingerprints (pidt.runs): what makes a run resume or start over, and
dvc.yaml's code deps, which the fingerprint hashes, kept honest."""

import ast
import json
import os
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml

from pidt import runs
from pidt.config import Params, from_dict


# ---------------------------------------------------------------------------
# dvc.yaml's code deps cover what each stage imports


def _module_file(src: Path, name: str) -> Path | None:
    base = src.joinpath(*name.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _imports(path: Path, src: Path) -> set[str]:
    """`pidt` modules named by every import statement of a file, at any depth
    (function-level lazy imports included), with their parent packages."""
    package = None  # the package relative imports resolve against (none for a script)
    if src in path.parents:
        parts = list(path.relative_to(src).with_suffix("").parts)
        package = parts[:-1]
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                assert package is not None, f"{path}: relative import outside the package"
                base = ".".join(package[: len(package) - node.level + 1] + ([node.module] if node.module else []))
            else:
                base = node.module
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)  # `from pidt import adapt` = a module
    out = set()
    for n in names:
        if n == "pidt" or n.startswith("pidt."):
            parts = n.split(".")
            out.update(".".join(parts[:i]) for i in range(1, len(parts) + 1))
    return {n for n in out if _module_file(src, n) is not None}


def import_closure(script: Path, src: Path) -> set[Path]:
    """Source files of every pidt module a stage script can import, directly
    or through other pidt modules: a superset of what one run imports (each
    executed import statement belongs to a module reached here)."""
    seen, todo = set(), [script]
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        todo.extend(_module_file(src, m) for m in _imports(path, src))
    return seen


def test_import_closure_follows_lazy_and_package_imports(tmp_path):
    src = tmp_path / "src"
    (src / "pidt" / "sub").mkdir(parents=True)
    (src / "pidt" / "__init__.py").write_text("")
    (src / "pidt" / "sub" / "__init__.py").write_text("from pidt.sub.deep import x\n")
    (src / "pidt" / "sub" / "deep.py").write_text("x = 1\n")
    (src / "pidt" / "a.py").write_text("def f():\n    from pidt import b\n")
    (src / "pidt" / "b.py").write_text("import json\nfrom . import c\n")
    (src / "pidt" / "c.py").write_text("")
    (src / "pidt" / "unused.py").write_text("")
    script = tmp_path / "stage.py"
    script.write_text("from pidt import a\nimport pidt.sub\n")
    got = {str(p.relative_to(tmp_path)) for p in import_closure(script, src)}
    assert got == {"stage.py", "src/pidt/__init__.py", "src/pidt/a.py", "src/pidt/b.py", "src/pidt/c.py",
                   "src/pidt/sub/__init__.py", "src/pidt/sub/deep.py"}


def test_dvc_yaml_code_deps_cover_every_module_a_stage_imports(repo_root):
    """The code fingerprint hashes dvc.yaml's deps; a module a stage imports
    but dvc.yaml does not list would change neither DVC's decision nor the
    fingerprint, and a stale model would survive an edit to it."""
    stages = yaml.safe_load((repo_root / "dvc.yaml").read_text())["stages"]
    src = repo_root / "src"
    missing = {}
    for name, spec in stages.items():
        script = repo_root / spec["cmd"].split()[1]
        deps = [repo_root / d for d in runs.code_deps(name, repo_root)]
        for f in sorted(import_closure(script, src)):
            if not any(f == d or d in f.parents for d in deps):
                missing.setdefault(name, []).append(str(f.relative_to(repo_root)))
    assert not missing, f"dvc.yaml deps miss files their stage imports: {missing}"


# ---------------------------------------------------------------------------
# code_fingerprint, stage_params


def _toy_project(tmp_path):
    (tmp_path / "src" / "pkg").mkdir(parents=True)
    (tmp_path / "src" / "pkg" / "model.py").write_text("WIDTH = 1\n")
    (tmp_path / "src" / "other.py").write_text("X = 1\n")
    (tmp_path / "stages").mkdir()
    (tmp_path / "stages" / "train.py").write_text("print('train')\n")
    (tmp_path / "data" / "in").mkdir(parents=True)
    (tmp_path / "data" / "in" / "x.bin").write_bytes(b"1")
    (tmp_path / "dvc.yaml").write_text(textwrap.dedent("""
        stages:
          make:
            cmd: python stages/make.py
            outs: [data/in]
          train:
            cmd: python stages/train.py
            deps: [stages/train.py, src/pkg, data/in]
            params: [model, train, evaluate.seeds]
            outs: [{models/out: {persist: true}}]
    """))
    return tmp_path


def test_code_fingerprint_follows_the_stage_code_deps_only(tmp_path):
    root = _toy_project(tmp_path)
    assert runs.code_deps("train", root) == ["stages/train.py", "src/pkg"]  # data/in is an out
    base = runs.code_fingerprint("train", root)
    (root / "src" / "other.py").write_text("X = 2\n")  # not a dep
    (root / "data" / "in" / "x.bin").write_bytes(b"2")  # data: fingerprinted separately
    (root / "src" / "pkg" / "__pycache__").mkdir()
    (root / "src" / "pkg" / "__pycache__" / "model.cpython-311.pyc").write_bytes(b"\0")
    assert runs.code_fingerprint("train", root) == base
    (root / "src" / "pkg" / "model.py").write_text("WIDTH = 1  # a comment\n")  # a one-line edit
    edited = runs.code_fingerprint("train", root)
    assert edited != base
    (root / "stages" / "train.py").write_text("print('train!')\n")
    assert runs.code_fingerprint("train", root) not in (base, edited)
    (root / "src" / "pkg" / "new.py").write_text("")  # a new module in a dep folder
    assert runs.code_fingerprint("train", root) != edited
    with pytest.raises(KeyError, match="no stage 'nope'"):
        runs.code_fingerprint("nope", root)


def test_code_fingerprint_outside_a_dvc_project_hashes_the_package(tmp_path):
    import pidt

    assert runs.code_deps("train", tmp_path) is None
    fp = runs.code_fingerprint("train", tmp_path)
    assert fp == runs.code_fingerprint("adapt", tmp_path) and len(fp) == 16
    assert Path(pidt.__file__).is_file()


def test_stage_params_are_the_effective_sections_dvc_yaml_lists(tmp_path):
    root = _toy_project(tmp_path)
    p = from_dict(Params, {"train": {"lr": 0.01}, "evaluate": {"seeds": [4, 5]}})
    got = runs.stage_params("train", runs.stage_one_params(p, "bc", 5), 5, root)
    assert set(got) == {"seed", "model", "train"} and got["seed"] == 5
    assert got["train"]["lr"] == 0.01 and got["model"]["variant"] == "bc"
    assert got["model"]["phnn"]["enabled"] is False  # stage one trains no PHNN
    # Outside a DVC project: every section.
    assert set(runs.stage_params("train", p, 5, tmp_path / "nowhere")) >= {"model", "train", "sim", "adapt"}


# ---------------------------------------------------------------------------
# prepare_run_dir, weights_hash


def test_prepare_run_dir_resumes_only_an_equal_fingerprint(tmp_path):
    run = tmp_path / "run"
    fp = {"params": {"lr": 0.1, "seeds": (0, 1)}, "code": "abc"}
    assert runs.prepare_run_dir(run, fp) is False  # fresh
    assert json.loads((run / "run.json").read_text()) == {"params": {"lr": 0.1, "seeds": [0, 1]}, "code": "abc"}
    (run / "checkpoints").mkdir()
    assert runs.prepare_run_dir(run, fp) is True  # same inputs: resumed, kept
    assert (run / "checkpoints").is_dir()
    assert runs.prepare_run_dir(run, dict(fp, code="abd")) is False  # stale: wiped
    assert not (run / "checkpoints").exists()
    assert json.loads((run / "run.json").read_text())["code"] == "abd"


def test_prepare_run_dir_wipes_a_start_without_fingerprint(tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints" / "5").mkdir(parents=True)
    assert runs.prepare_run_dir(run, {"a": 1}) is False
    assert sorted(os.listdir(run)) == ["run.json"]


def test_weights_hash_is_by_content():
    import jax
    from flax import nnx

    from pidt.models.build import build_model

    p = from_dict(Params, {"model": {"tiny": {"width": 16, "blocks": 1, "heads": 2, "point_width": 8}}})
    a, b = build_model(p), build_model(p)
    assert runs.weights_hash(a) == runs.weights_hash(b)  # equal arrays, different objects
    pure = nnx.to_pure_dict(nnx.state(a))
    assert runs.weights_hash(pure) == runs.weights_hash(a)
    leaves, treedef = jax.tree.flatten(pure)
    moved = np.array(leaves[-1])
    moved.flat[0] += np.float32(1e-3)
    assert runs.weights_hash(jax.tree.unflatten(treedef, leaves[:-1] + [moved])) != runs.weights_hash(a)


def test_dvc_yaml_monitor_plots_overlay_every_training_seed(repo_root):
    """The top-level plots draw one line per seed of evaluate.seeds, x = the training step."""
    import yaml

    from pidt.config import load_params

    seeds = load_params(repo_root / "params.yaml").evaluate.seeds
    plots = yaml.safe_load((repo_root / "dvc.yaml").read_text())["plots"]
    assert plots, "dvc.yaml has no top-level plots"
    for entry in plots:
        (name, spec), = entry.items()
        assert spec["x"] == "step", name
        files = list(spec["y"])
        assert len(files) == len(seeds), (name, files)
        for seed, f in zip(seeds, files):
            assert f"seed-{seed}/" in f and f.endswith(f"/monitor/{spec['y'][f]}.tsv"), (name, f)
