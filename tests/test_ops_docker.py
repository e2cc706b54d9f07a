"""The Dockerfile, checked without a Docker engine: its instructions parse, what it copies
exists, and the commands it runs are commands of the installed ``rooflander``."""

from __future__ import annotations

import json
import shlex
import subprocess
from pathlib import Path

from typer.testing import CliRunner

from app.cli import cli
from app.service import this_rooflander

REPO = Path(__file__).resolve().parent.parent
DOCKERFILE = REPO / "Dockerfile"
INSTRUCTIONS = {
    "FROM", "RUN", "CMD", "LABEL", "EXPOSE", "ENV", "ADD", "COPY", "ENTRYPOINT", "VOLUME",
    "USER", "WORKDIR", "ARG", "ONBUILD", "STOPSIGNAL", "HEALTHCHECK", "SHELL",
}  # fmt: skip


def instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined and comments dropped."""
    out: list[tuple[str, str]] = []
    buf = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not buf and (not line or line.startswith("#")):
            continue
        if buf and line.startswith("#"):
            continue
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        buf += line
        word, _, rest = buf.partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    assert not buf, "dangling continuation"
    return out


def _argv(args: str) -> list[str]:
    """An exec-form (JSON array) or shell-form argument list."""
    if args.startswith("["):
        value = json.loads(args)
        assert isinstance(value, list)
        return [str(v) for v in value]
    return shlex.split(args)


def test_dockerfile_is_a_slim_non_root_image_that_runs_the_demo() -> None:
    ins = instructions(DOCKERFILE.read_text())
    words = [w for w, _ in ins]
    assert set(words) <= INSTRUCTIONS, set(words) - INSTRUCTIONS
    assert ins[0][0] == "FROM" and ins[0][1].startswith("python:3.11-slim")
    users = [a for w, a in ins if w == "USER"]
    assert users and users[-1] not in ("root", "0")
    assert any(w == "RUN" and "useradd" in a and users[-1] in a for w, a in ins)
    assert words.index("USER") < words.index("ENTRYPOINT")
    entry = _argv(dict(ins)["ENTRYPOINT"])
    cmd = _argv(dict(ins)["CMD"])
    assert entry == ["rooflander"] and cmd == ["demo"]
    health = dict(ins)["HEALTHCHECK"]
    assert "CMD" in health and "rooflander" in health
    # the image's usage: fly with the host's network for a real vehicle
    assert "--network host" in DOCKERFILE.read_text() and " fly " in DOCKERFILE.read_text()


def test_everything_the_image_copies_is_in_the_repo() -> None:
    for word, args in instructions(DOCKERFILE.read_text()):
        if word != "COPY":
            continue
        *sources, _dest = _argv(args)
        for src in sources:
            assert (REPO / src).exists(), f"COPY {src}: missing from the repository"
    ignored = (REPO / ".dockerignore").read_text().split()
    assert "flightlogs" in ignored and ".venv" in ignored and ".git" in ignored


def test_the_images_commands_are_commands_of_the_cli() -> None:
    """ENTRYPOINT + CMD, the healthcheck and the usage lines name real subcommands."""
    text = DOCKERFILE.read_text()
    runner = CliRunner()
    subcommands = {"demo", "settings", "fly", "report"}
    for line in text.splitlines():
        if "rooflander " in line and "docker run" in line:
            subcommands.add(line.split("rooflander", 2)[-1].split()[0])
    for sub in sorted(subcommands):
        if not sub.isidentifier():
            continue
        res = runner.invoke(cli, [sub, "--help"])
        assert res.exit_code == 0, (sub, res.output)


def test_the_build_and_health_checks_run_in_a_plain_install(tmp_path: Path) -> None:
    """`rooflander settings` (the build's check and the healthcheck) in the installed program,
    outside the repo, as in the image's WORKDIR."""
    exe = this_rooflander()
    assert exe.exists()
    res = subprocess.run(
        [str(exe), "settings"], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["profile"] == "defaults"
    res = subprocess.run(
        [str(exe), "demo", "--help"], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0 and "--speed-kmh" in res.stdout
