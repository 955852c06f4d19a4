"""Every `fluxtrack ...` command line in README's "Usage" and "Running against a real inverter"
sections is parsed by the real command-line parser (a renamed flag or a missing option fails
here), and the quick ones are run end to end on a `virtual` bus.

Substitutions (README text -> what the test uses), applied token by token:
  -i socketcan -c vcan0 / can0    -> -i virtual -c readme-<k>   (no CAN hardware in CI)
  [OPTION ...]                    -> the option given (brackets dropped); a|b -> a
  DRIVE -> 0, N -> 1, NAME -> im-load-step, S -> 60, ENDPOINT -> tcp/127.0.0.1:7499
  FILE / session.log / run.csv / est.csv / report/ / faults/ / DIR -> files in a temp folder
  my.toml -> service/fluxtrack.toml, my-motor.toml -> sim_ecu/machines/im-paper.toml
Run end to end (short): `scenario list`, `sim-ecu` (--duration 0.01), `serve` (--duration 0.3,
--no-zenoh), `replay run.csv`; the rest (demo, bench, faults, monitor, foxglove, plot, scenario
run) take minutes, root or a zenoh peer and are run by their own tests: here they are parsed.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from fluxtrack.cli import COMMANDS, build_parser, main

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _section(title: str, end: str) -> str:
    i = README.index(title)
    return README[i:README.index(end, i + len(title))]


def readme_commands() -> list[str]:
    usage = _section("## Usage", "\n## ")
    block = usage[usage.index("```sh"):usage.index("```", usage.index("```sh") + 5)]
    lines = [ln.split("#", 1)[0].strip() for ln in block.splitlines()]
    cmds = [ln for ln in lines if ln.startswith("fluxtrack ")]
    real = _section("## Running against a real inverter", "\nDeployment")
    cmds += [c for c in re.findall(r"`(fluxtrack [^`]+)`", real)]
    return cmds


PLACEHOLDERS = {"DRIVE": "0", "N": "1", "NAME": "im-load-step", "S": "60", "ENDPOINT": "tcp/127.0.0.1:7499"}


def substitute(cmd: str, tmp: Path, k: int) -> list[str]:
    cmd = re.sub(r"\[([^\]]*)\]", r"\1", cmd)  # optional parts: given
    out: list[str] = []
    files = {"FILE": "session.mcap", "session.log": "session.log", "run.csv": "run.csv", "est.csv": "est.csv",
             "report/": "report", "faults/": "faults", "DIR": "plots"}
    for tok in cmd.split()[1:]:
        if "|" in tok and not tok.startswith("-"):
            tok = tok.split("|")[0]
        if tok in PLACEHOLDERS:
            tok = PLACEHOLDERS[tok]
        elif tok in files:
            tok = str(tmp / files[tok])
        elif tok == "my.toml":
            tok = str(ROOT / "service" / "fluxtrack.toml")
        elif tok == "my-motor.toml":
            tok = str(ROOT / "sim_ecu" / "machines" / "im-paper.toml")
        elif tok == "service/fluxtrack.toml":
            tok = str(ROOT / tok)
        elif tok == "socketcan":
            tok = "virtual"
        elif tok in ("vcan0", "can0"):
            tok = f"readme-{k}"
        out.append(tok)
    return out


COMMAND_LINES = readme_commands()


def test_the_readme_sections_have_their_commands():
    names = {c.split()[1] for c in COMMAND_LINES}
    assert {"sim-ecu", "serve", "monitor", "demo", "scenario", "replay", "bench", "faults"} <= names
    assert len(COMMAND_LINES) >= 15


@pytest.mark.parametrize("cmd", COMMAND_LINES)
def test_every_readme_command_line_parses(cmd, tmp_path):
    import importlib

    argv = substitute(cmd, tmp_path, 0)
    parser, subparsers = build_parser()
    name = argv[0]
    assert name in COMMANDS, f"README names an unknown command: {cmd}"
    importlib.import_module(COMMANDS[name][0]).add_arguments(subparsers[name])
    try:
        parser.parse_args(argv)
    except SystemExit as exc:  # argparse: an unknown option, a missing argument
        pytest.fail(f"README command does not parse ({exc.code}): {cmd!r} -> {argv}")


def _find(prefix: str) -> str:
    return next(c for c in COMMAND_LINES if c.startswith(prefix))


def test_quick_readme_commands_run(tmp_path, capsys):
    assert main(substitute(_find("fluxtrack scenario list"), tmp_path, 1)) == 0
    assert "im-stf-paper" in capsys.readouterr().out
    argv = substitute(_find("fluxtrack sim-ecu"), tmp_path, 2) + ["--duration", "0.01"]
    assert main(argv) == 0
    argv = substitute(_find("fluxtrack serve --config service/fluxtrack.toml"), tmp_path, 3)
    assert main(argv + ["--no-zenoh", "--duration", "0.3"]) == 0
    # the real-inverter serve line, recording (to a virtual bus with nobody on it)
    argv = substitute(_find("fluxtrack serve --config my.toml"), tmp_path, 4)
    assert main(argv + ["--no-zenoh", "--duration", "0.3"]) == 0 and (tmp_path / "session.log").exists()
    # replay run.csv: a sample CSV of a short sim run
    from fluxtrack.sim_ecu.drive import run
    from fluxtrack.sim_ecu.scenario import load_scenario
    from fluxtrack.tools.samples_io import read_estimates_csv, write_samples_csv

    tr = run(load_scenario("im-load-step").shortened(0.05))
    write_samples_csv(tmp_path / "run.csv", tr.t, tr.i_s_ab, tr.u_s_ab)
    assert main(substitute(_find("fluxtrack replay run.csv"), tmp_path, 5)) == 0
    assert len(read_estimates_csv(tmp_path / "est.csv")["t"]) == len(tr.t)
