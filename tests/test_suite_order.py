"""The suite's schedule: under pyproject's addopts the tests marked `long`
start first, beside the other xdist process's files, whatever their files'
test counts (xdist's default order ran the one-test pipeline file last)."""

import inspect
import re
import shlex
import tomllib

pytest_plugins = ["pytester"]


def test_long_tests_start_first_under_the_projects_addopts(pytester, repo_root):
    import conftest  # tests/conftest.py: its collection hook, as the suite runs it

    addopts = tomllib.loads((repo_root / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]["addopts"]
    pytester.makeconftest("import pytest\n\n" + inspect.getsource(conftest.pytest_collection_modifyitems))
    pytester.makeini("[pytest]\nmarkers =\n    long: x\n")
    many = "".join(f"def test_{i}():\n    pass\n" for i in range(4))
    pytester.makepyfile(test_a=many, test_b=many, test_z="import pytest\n\n@pytest.mark.long\ndef test_one():\n    pass\n")
    args = [a for a in shlex.split(addopts) if not a.startswith("--durations")]
    res = pytester.runpytest_subprocess(*args, "-v", "-p", "no:cacheprovider")
    res.assert_outcomes(passed=9)
    # Each process's tests in the order it ran them: the long test is its process's first.
    ran = re.findall(r"\[(gw\d+)\] \[ *\d+%\] PASSED (\S+)", res.stdout.str())
    (worker,) = {w for w, test in ran if test == "test_z.py::test_one"}
    assert [test for w, test in ran if w == worker][0] == "test_z.py::test_one", ran
