"""The Dockerfile cannot be built here (no Docker engine); keep it consistent with the README's
install instead: the same `pip install` (editable or not, extras, -r files), the `epneu-run`
entry point from pyproject.toml, a Python that satisfies requires-python, and a build context
that carries what the install needs."""
from __future__ import annotations

import fnmatch
import json
import re
import shlex
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Used only while README.md does not exist yet; once it does, its fenced code blocks rule.
README_INSTALL_FALLBACK = "python3 -m venv .venv && .venv/bin/pip install -e '.[test]'"


# --- README -----------------------------------------------------------------------
def fenced_blocks(markdown: str) -> list[str]:
    blocks, cur, fence = [], None, None
    for line in markdown.splitlines():
        m = re.match(r"^\s*(`{3,}|~{3,})", line)
        if cur is None and m:
            cur, fence = [], m.group(1)
        elif cur is not None and line.strip().startswith(fence):
            blocks.append("\n".join(cur))
            cur = None
        elif cur is not None:
            cur.append(line)
    return blocks


def shell_commands(text: str) -> list[list[str]]:
    """Split shell text into simple commands (line continuations, &&, ||, ;), tokenised."""
    text = re.sub(r"\\\n", " ", text)
    out = []
    for line in text.splitlines():
        line = re.sub(r"^\s*[$#>]\s+", "", line) if re.match(r"^\s*[$>]\s", line) else line
        if line.lstrip().startswith("#"):
            continue
        try:
            toks = shlex.split(line, comments=True)
        except ValueError:
            continue
        cmd: list[str] = []
        for t in toks:
            if t in ("&&", "||", ";", "|"):
                if cmd:
                    out.append(cmd)
                cmd = []
            else:
                cmd.append(t)
        if cmd:
            out.append(cmd)
    return out


def pip_installs(text: str) -> list[list[str]]:
    """The argument lists of every `pip install` / `python -m pip install` in the text."""
    found = []
    for cmd in shell_commands(text):
        for i, tok in enumerate(cmd):
            is_pip = tok.rsplit("/", 1)[-1] in ("pip", "pip3") or (tok == "pip" and i > 0 and cmd[i - 1] == "-m")
            if is_pip and i + 1 < len(cmd) and cmd[i + 1] == "install":
                found.append(cmd[i + 2:])
                break
    return found


def readme_install() -> tuple[str, list[str]]:
    readme = ROOT / "README.md"
    if not readme.exists():
        return "fallback constant", pip_installs(README_INSTALL_FALLBACK)[0]
    installs = [args for block in fenced_blocks(readme.read_text()) for args in pip_installs(block)]
    # the project's own install: the one that names the checkout (".", "-e .", ".[...]")
    own = [a for a in installs if any(summary(a)["targets"])]
    assert own, "README.md has no fenced `pip install` of the project (e.g. pip install -e '.[test]')"
    return "README.md", own[0]


def summary(args: list[str]) -> dict:
    """What an install installs: the project (editable?, extras) and requirement files."""
    targets, reqs, editable, pkgs = [], [], False, []
    i = 0
    while i < len(args):
        a = args[i]
        if a in ("-e", "--editable"):
            editable = True
            i += 1
            continue
        if a in ("-r", "--requirement", "-c", "--constraint"):
            reqs.append(args[i + 1])
            i += 2
            continue
        if a.startswith("-"):
            i += 1
            continue
        m = re.fullmatch(r"(\.|\./?|/opt/epneu-rt/?)(\[([^\]]*)\])?", a)
        if m:
            targets.append(frozenset(x.strip() for x in (m.group(3) or "").split(",") if x.strip()))
        else:
            pkgs.append(a)
        i += 1
    return {"targets": targets, "editable": editable, "requirements": sorted(reqs), "packages": sorted(pkgs)}


# --- Dockerfile -------------------------------------------------------------------
def dockerfile_instructions() -> list[tuple[str, str]]:
    text = (ROOT / "Dockerfile").read_text()
    out, buf = [], ""
    for line in text.splitlines():
        if not buf and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if buf and line.lstrip().startswith("#"):
            continue  # comment lines inside a continued instruction
        if line.rstrip().endswith("\\"):
            buf += line.rstrip()[:-1] + " "
            continue
        buf += line
        word, _, rest = buf.strip().partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    return out


def exec_form(value: str) -> list[str]:
    value = value.strip()
    if value.startswith("["):
        return json.loads(value)
    return ["/bin/sh", "-c", value]


@pytest.fixture(scope="module")
def docker():
    return dockerfile_instructions()


@pytest.fixture(scope="module")
def pyproject():
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_install_matches_readme(docker):
    source, readme_args = readme_install()
    runs = " \n".join(v for k, v in docker if k == "RUN")
    docker_installs = pip_installs(runs)
    assert docker_installs, "the Dockerfile has no `pip install`"
    want = summary(readme_args)
    got = [summary(a) for a in docker_installs]
    own = [g for g in got if g["targets"]]
    assert len(own) == 1, f"expected exactly one install of the project, got {got}"
    assert own[0] == want, f"Dockerfile installs {own[0]}, {source} says {want}"
    # nothing installed in the image that the README does not install
    assert all(g == own[0] for g in got), got
    # and the venv is made the README's way too
    assert any(c[:3] == ["python3", "-m", "venv"] for c in shell_commands(runs))


def test_extras_exist_in_pyproject(pyproject):
    _, args = readme_install()
    extras = set().union(*summary(args)["targets"])
    assert extras <= set(pyproject["project"].get("optional-dependencies", {})), extras


def test_entry_point_is_epneu_run(docker, pyproject):
    scripts = pyproject["project"]["scripts"]
    entry = [v for k, v in docker if k == "ENTRYPOINT"]
    cmd = [v for k, v in docker if k == "CMD"]
    assert entry, "no ENTRYPOINT"
    argv = exec_form(entry[-1]) + (exec_form(cmd[-1]) if cmd else [])
    assert entry[-1].lstrip().startswith("["), "exec form, so epneu-run gets the signals itself"
    assert Path(argv[0]).name == "epneu-run" and "epneu-run" in scripts
    # the venv the README's install created, in the WORKDIR where it was run
    workdirs_before_install = []
    for k, v in docker:
        if k == "WORKDIR":
            workdirs_before_install.append(v)
        if k == "RUN" and pip_installs(v):
            break
    assert argv[0] == f"{workdirs_before_install[-1].rstrip('/')}/.venv/bin/epneu-run", argv
    assert argv[1:] == ["--config", "/etc/epneu-rt/bench.yaml", "--duration", "0"]


def test_python_matches_the_project(docker, pyproject):
    base = next(v for k, v in docker if k == "FROM")
    m = re.match(r"python:(\d+)\.(\d+)", base)
    assert m, base
    ver = (int(m.group(1)), int(m.group(2)))
    req = pyproject["project"]["requires-python"]
    lo = tuple(int(x) for x in re.search(r">=\s*(\d+)\.(\d+)", req).groups())
    assert ver >= lo and ver == (3, 11), (base, req)


def test_runs_unprivileged(docker):
    users = [v for k, v in docker if k == "USER"]
    assert users and users[-1] not in ("root", "0"), users


def _ignored(path: str, patterns: list[str]) -> bool:
    """Docker's .dockerignore rules, simplified: last match wins, '!' re-includes, a match on a
    parent folder excludes what is below it."""
    parts = path.split("/")
    result = False
    for pat in patterns:
        neg = pat.startswith("!")
        p = pat[1:] if neg else pat
        p = p.strip("/")
        for n in range(1, len(parts) + 1):
            prefix = "/".join(parts[:n])
            if fnmatch.fnmatchcase(prefix, p) or (p.startswith("**/") and
                                                  (fnmatch.fnmatchcase(prefix, p[3:]) or
                                                   fnmatch.fnmatchcase(prefix.split("/")[-1], p[3:]))):
                result = not neg
                break
    return result


def test_dockerignore_keeps_what_the_install_needs_and_drops_host_builds(pyproject):
    patterns = [l.strip() for l in (ROOT / ".dockerignore").read_text().splitlines()
                if l.strip() and not l.lstrip().startswith("#")]
    needed = ["pyproject.toml", pyproject["project"].get("readme", "README.md")]
    needed += [f"{p.rstrip('.*').replace('.', '/')}/__init__.py"
               for p in pyproject["tool"]["setuptools"]["packages"]["find"]["include"]]
    for pkg, globs in pyproject["tool"]["setuptools"].get("package-data", {}).items():
        needed += [f"{'epneu_rt/control' if pkg == '*' else pkg}/{g}" for g in globs]
    for path in needed:
        assert not _ignored(path, patterns), f"{path} is excluded from the build context"
    for path in (".venv/bin/python", ".git/HEAD", "epneu_rt/__pycache__/x.pyc", "runs/run.mcap",
                 "epneu_rt.egg-info/PKG-INFO", "x.mcap", "epneu_rt/sim/plant.cpython-311-x86_64-linux-gnu.so",
                 "epneu_rt/sim/plant.c", "epneu_rt/_compiled.json"):
        assert _ignored(path, patterns), f"{path} would be copied into the image"
    assert not _ignored("tests/data/small.mcap", patterns)


def test_docs_name_the_flags():
    text = (ROOT / "docs" / "container.md").read_text()
    for flag in ("--network host", "--cap-add SYS_NICE", "--ulimit rtprio=99", "--ulimit memlock=-1",
                 "--cap-add NET_ADMIN"):
        assert flag in text, flag


# --- the parser itself ---------------------------------------------------------
def test_parser_reads_typical_readme_forms():
    md = ("Install:\n\n```sh\n$ python3 -m venv .venv && .venv/bin/pip install -e '.[test]'\n```\n"
          "```\npip install -e \".[test, docs]\" -r requirements.txt\n```\n")
    a, b = [x for blk in fenced_blocks(md) for x in pip_installs(blk)]
    assert summary(a) == {"targets": [frozenset({"test"})], "editable": True, "requirements": [], "packages": []}
    assert summary(b)["targets"] == [frozenset({"test", "docs"})] and summary(b)["requirements"] == ["requirements.txt"]
    assert pip_installs("python -m pip install .")[0] == ["."]
