"""Keep the Dockerfile consistent with the README's install and pyproject.toml (scripts/container-ci
builds and runs the image in CI; these checks need no container tool): the README's `pip install`
of the project, made non-editable and with the `test` extra replaced by the daemon image's
extras (IMAGE_EXTRAS; the same other extras, -r files and packages), into a venv that the runtime stage carries; the `epneu-run` entry point from
pyproject.toml; a base image taken from the BASE build argument whose default is a Python that
satisfies requires-python; the compiled-build check run on the installed package (outside any
source tree) in the runtime stage, which has no compiler; and a build context that carries what
the install needs."""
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
# What the daemon's image adds to the package's own dependencies (pyproject's extras): the live
# view (a bench's view of its runs); not the study tools ([sweep], [report]) nor the tests.
IMAGE_EXTRAS = frozenset({"live"})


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


def build_args(instructions) -> dict[str, str]:
    """The ARGs declared before the first FROM, with their defaults (None: no default)."""
    out = {}
    for k, v in instructions:
        if k == "FROM":
            break
        if k == "ARG":
            name, eq, default = v.partition("=")
            out[name.strip()] = default.strip().strip('"') if eq else None
    return out


def stages(instructions) -> list[dict]:
    """The build stages: each FROM's image (as written), its name, and its instructions."""
    out = []
    for k, v in instructions:
        if k == "FROM":
            words = v.split()
            name = words[2] if len(words) == 3 and words[1].upper() == "AS" else None
            out.append({"from": words[0], "name": name, "body": []})
        elif out:
            out[-1]["body"].append((k, v))
    return out


def workdir_at(body, upto: int | None = None) -> str:
    """A stage's working directory before instruction `upto` (WORKDIR as Docker resolves it)."""
    cwd = "/"
    for k, v in body[:upto]:
        if k == "WORKDIR":
            cwd = str(Path(cwd, v)) if not v.startswith("/") else v
    return cwd


def venvs_made(stage) -> list[str]:
    """The absolute paths of the venvs a stage's RUNs create with `python3 -m venv PATH`."""
    found = []
    for i, (k, v) in enumerate(stage["body"]):
        if k == "RUN":
            for c in shell_commands(v):
                if c[:3] == ["python3", "-m", "venv"] and len(c) > 3:
                    found.append(str(Path(workdir_at(stage["body"], i), c[-1])))
    return found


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


def test_install_is_the_readmes_without_editable_and_test_extras(docker):
    source, readme_args = readme_install()
    runs = " \n".join(v for k, v in docker if k == "RUN")
    docker_installs = pip_installs(runs)
    assert docker_installs, "the Dockerfile has no `pip install`"
    readme = summary(readme_args)
    # the image is not a development checkout: a normal install, no test tools
    want = {"targets": [(t - {"test"}) | IMAGE_EXTRAS for t in readme["targets"]], "editable": False,
            "requirements": readme["requirements"], "packages": readme["packages"]}
    got = [summary(a) for a in docker_installs]
    own = [g for g in got if g["targets"]]
    assert len(own) == 1, f"expected exactly one install of the project, got {got}"
    assert own[0] == want, f"Dockerfile installs {own[0]}; {source} says {readme}, so the image wants {want}"
    # nothing installed in the image that the README does not install
    assert all(g == own[0] for g in got), got


def test_install_goes_into_a_venv_the_runtime_stage_carries(docker):
    """`python3 -m venv V && V/bin/pip install .` in some stage; V (the whole venv, at the same
    path: its scripts name their interpreter by path) in the runtime stage."""
    st = stages(docker)
    made = {v: s for s in st for v in venvs_made(s)}
    assert made, "no `python3 -m venv` in the Dockerfile"
    pips = []
    for s in st:
        for i, (k, v) in enumerate(s["body"]):
            if k == "RUN":
                for c in shell_commands(v):
                    if pip_installs(shlex.join(c)):
                        pips.append(str(Path(workdir_at(s["body"], i), c[0])))
    assert pips and all(Path(p).parent.parent.as_posix() in made and Path(p).parent.name == "bin"
                        for p in pips), (pips, list(made))
    venv = str(Path(pips[0]).parent.parent)
    final = st[-1]
    if made[venv] is not final:
        copies = [shlex.split(v) for k, v in final["body"] if k == "COPY"]
        src = made[venv]["name"] or str(st.index(made[venv]))
        assert any(c[0] == f"--from={src}" and [x.rstrip("/") for x in c[1:]] == [venv, venv] for c in copies), \
            f"the runtime stage does not COPY --from={src} {venv} {venv}: {copies}"


def test_extras_exist_in_pyproject(pyproject):
    _, args = readme_install()
    extras = set().union(*summary(args)["targets"])
    assert extras <= set(pyproject["project"].get("optional-dependencies", {})), extras
    # the extra the image leaves out is the one the README installs for the tests; the image's own exist
    assert "test" in pyproject["project"].get("optional-dependencies", {})
    assert IMAGE_EXTRAS <= set(pyproject["project"]["optional-dependencies"]), IMAGE_EXTRAS


def test_entry_point_is_epneu_run(docker, pyproject):
    scripts = pyproject["project"]["scripts"]
    entry = [v for k, v in docker if k == "ENTRYPOINT"]
    cmd = [v for k, v in docker if k == "CMD"]
    assert entry, "no ENTRYPOINT"
    argv = exec_form(entry[-1]) + (exec_form(cmd[-1]) if cmd else [])
    assert entry[-1].lstrip().startswith("["), "exec form, so epneu-run gets the signals itself"
    assert Path(argv[0]).name == "epneu-run" and "epneu-run" in scripts
    # the script of the venv the project was installed into
    venvs = [v for s in stages(docker) for v in venvs_made(s)]
    assert argv[0] == f"{venvs[-1]}/bin/epneu-run", (argv, venvs)
    assert argv[1:] == ["--config", "/etc/epneu-rt/bench.yaml", "--duration", "0"]


def test_base_is_a_build_argument_defaulting_to_the_public_image(docker):
    args = build_args(docker)
    assert args.get("BASE") == "python:3.11-slim-bookworm", args
    st = stages(docker)
    names = {s["name"] for s in st if s["name"]}
    for s in st:   # every stage starts from BASE (or from an earlier stage)
        assert s["from"] in ("${BASE}", "$BASE") or s["from"] in names, s["from"]
    assert st[-1]["from"] in ("${BASE}", "$BASE"), st[-1]["from"]


def test_python_matches_the_project(docker, pyproject):
    base = re.sub(r"^\$\{?BASE\}?$", build_args(docker).get("BASE") or "",
                  next(v for k, v in docker if k == "FROM").split()[0])
    m = re.match(r"python:(\d+)\.(\d+)", base)
    assert m, base
    ver = (int(m.group(1)), int(m.group(2)))
    req = pyproject["project"]["requires-python"]
    lo = tuple(int(x) for x in re.search(r">=\s*(\d+)\.(\d+)", req).groups())
    assert ver >= lo and ver == (3, 11), (base, req)


COMPILED_CHECK = 'import epneu_rt._build as b, epneu_rt.runtime.loop; assert b.compiled(), b.status()'


def test_runtime_stage_checks_the_installed_build_is_compiled(docker):
    """In the runtime stage, from a directory that holds no source tree: the installed package
    (a source tree on sys.path would answer for it), and no C compiler left in the image."""
    final = stages(docker)[-1]
    source_dirs = {str(Path(workdir_at(final["body"], i), shlex.split(v)[-1]))
                   for i, (k, v) in enumerate(final["body"])
                   if k == "COPY" and not v.startswith("--from") and shlex.split(v)[0] in (".", "./")}
    checked = False
    for i, (k, v) in enumerate(final["body"]):
        if k != "RUN":
            continue
        cwd = workdir_at(final["body"], i)
        for c in shell_commands(v):
            if c[:1] == ["cd"] and len(c) > 1:
                cwd = str(Path(cwd, c[1]))
            if len(c) == 3 and c[0].endswith("/bin/python") and c[1] == "-c" and c[2] == COMPILED_CHECK:
                assert cwd not in source_dirs, f"run the check outside the source tree ({cwd}), e.g. cd / first"
                checked = True
    assert checked, f"the runtime stage does not run `python -c {COMPILED_CHECK!r}`"
    installs = [c for k, v in final["body"] if k == "RUN" for c in shell_commands(v)
                if c[:2] == ["apt-get", "install"] and "gcc" in c]
    assert not installs, "a C compiler is installed in the runtime stage"


def test_runtime_stage_has_the_configurations(docker):
    final = stages(docker)[-1]
    copies = [shlex.split(v) for k, v in final["body"] if k == "COPY"]
    assert ["configs/", "/opt/epneu-rt/configs/"] in [[c[0].rstrip("/") + "/", c[-1].rstrip("/") + "/"]
                                                       for c in copies if len(c) == 2], copies
    assert (ROOT / "configs" / "sim.yaml").exists()


def test_runs_unprivileged(docker):
    users = [v for k, v in stages(docker)[-1]["body"] if k == "USER"]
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
    needed += [f"configs/{p.name}" for p in (ROOT / "configs").glob("*.yaml")]   # COPY configs/
    assert len(needed) > 2, "no configs/*.yaml"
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
    for words in ("--build-arg BASE=", "scripts/container-ci"):
        assert words in text, words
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
