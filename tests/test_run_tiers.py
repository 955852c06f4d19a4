"""tests/run_tiers.py (what `./run.sh test` runs) on a fake checkout: real pytest over a few
host and vcan tests, a fake VM runner and a fake install-deps.sh (nothing is apt-installed).

What must hold: as root with FLUXTRACK_INSTALL_VCAN_DEPS=1 the VM is installed and the tier
runs; without root one line says what to run; a tier that did not run counts its tests as
skipped in the `total:` line; FLUXTRACK_REQUIRE_VCAN=1 (.ci/run) fails when the tier did not run."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

RUN_TIERS = Path(__file__).resolve().parent / "run_tiers.py"

FAKE_RUNNER = r'''
import os, sys
from pathlib import Path
here = Path(__file__).resolve().parent
installed = (here / "installed").exists()
if "--check" in sys.argv:
    sys.exit(0 if installed else 3)
if not installed:
    print("vcan-vm: PREREQUISITES MISSING: qemu")
    sys.exit(3)
args = sys.argv[sys.argv.index("--") + 1:]
(here / "vm-args").write_text("\n".join(args))
fail = os.environ.get("FAKE_VM_FAIL") == "1"
junit = Path(sys.argv[sys.argv.index("--junitxml") + 1])
junit.parent.mkdir(parents=True, exist_ok=True)
junit.write_text(f'<testsuites><testsuite tests="3" failures="{int(fail)}" errors="0" skipped="0"/></testsuites>')
sys.exit(1 if fail else 0)
'''

FAKE_INSTALL = """\
#!/bin/bash
echo "fake install-deps ran"
[ "${FAKE_INSTALL_FAIL:-0}" = 1 ] && exit 1
touch "$(dirname "$0")/installed"
"""

# run_tiers with os.geteuid answering FAKE_EUID: the root check is the one thing faked
AS_EUID = ("import os, runpy, sys; os.geteuid = lambda: int(os.environ['FAKE_EUID']); "
           "sys.argv = sys.argv[1:]; runpy.run_path(sys.argv[0], run_name='__main__')")


@pytest.fixture
def checkout(tmp_path):
    repo = tmp_path / "repo"
    (repo / "tests" / "vcan").mkdir(parents=True)
    (repo / "deploy" / "vcan-vm").mkdir(parents=True)
    shutil.copy(RUN_TIERS, repo / "tests" / "run_tiers.py")
    (repo / "pytest.ini").write_text("[pytest]\nmarkers =\n    vcan: needs vcan\n")
    (repo / "tests" / "test_host.py").write_text(textwrap.dedent("""\
        def test_h_one():
            assert 1 + 1 == 2
        def test_h_two():
            assert "ab".upper() == "AB"
    """))
    (repo / "tests" / "vcan" / "test_v.py").write_text(textwrap.dedent("""\
        import pytest
        pytestmark = pytest.mark.vcan
        def test_v_one(): pass
        def test_v_two(): pass
        @pytest.mark.parametrize("x", [1])
        def test_v_three(x): pass
    """))
    (repo / "deploy" / "vcan-vm" / "run.py").write_text(FAKE_RUNNER)
    inst = repo / "deploy" / "vcan-vm" / "install-deps.sh"
    inst.write_text(FAKE_INSTALL)
    inst.chmod(0o755)

    def run(*args: str, euid: int = 0, **env: str) -> subprocess.CompletedProcess:
        e = {k: v for k, v in os.environ.items() if not k.startswith(("FLUXTRACK_", "FAKE_", "PYTEST_"))}
        e.update({"FLUXTRACK_VCAN_DIRECT": "0", "FAKE_EUID": str(euid)}, **env)
        return subprocess.run([sys.executable, "-c", AS_EUID, str(repo / "tests" / "run_tiers.py"), *args],
                              cwd=repo, env=e, capture_output=True, text=True, timeout=300)

    run.repo = repo
    return run


def _total(out: str) -> str:
    return [line for line in out.splitlines() if line.startswith("total:")][-1]


def test_root_installs_the_vm_and_runs_the_tier(checkout):
    r = checkout(FLUXTRACK_INSTALL_VCAN_DEPS="1", FLUXTRACK_REQUIRE_VCAN="1")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "fake install-deps ran" in r.stdout
    assert (checkout.repo / "deploy" / "vcan-vm" / "installed").exists()
    assert _total(r.stdout) == "total: 5 passed, 0 failed, 0 skipped"


def test_without_root_one_line_says_what_to_run_and_counts_skipped(checkout):
    r = checkout(euid=1000, FLUXTRACK_INSTALL_VCAN_DEPS="1")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "fake install-deps ran" not in r.stdout
    assert not (checkout.repo / "deploy" / "vcan-vm" / "installed").exists()
    hint = [line for line in r.stdout.splitlines() if "===== tier vcan" in line]
    assert len(hint) == 1 and "needs root" in hint[0] and "sudo bash deploy/vcan-vm/install-deps.sh" in hint[0]
    # the three vcan tests that did not run are skipped, not nothing
    assert _total(r.stdout) == "total: 2 passed, 0 failed, 3 skipped"


def test_require_vcan_fails_when_the_tier_did_not_run(checkout):
    r = checkout(euid=1000, FLUXTRACK_INSTALL_VCAN_DEPS="1", FLUXTRACK_REQUIRE_VCAN="1")
    assert r.returncode != 0
    assert _total(r.stdout) == "total: 2 passed, 0 failed, 3 skipped"
    assert "FLUXTRACK_REQUIRE_VCAN=1" in r.stdout.strip().splitlines()[-1]


def test_failed_install_skips_the_tier_and_ci_fails(checkout):
    r = checkout(FLUXTRACK_INSTALL_VCAN_DEPS="1", FAKE_INSTALL_FAIL="1")
    assert r.returncode == 0 and "fake install-deps ran" in r.stdout
    assert "install-deps.sh failed (exit 1)" in r.stdout
    assert _total(r.stdout) == "total: 2 passed, 0 failed, 3 skipped"
    r = checkout(FLUXTRACK_INSTALL_VCAN_DEPS="1", FAKE_INSTALL_FAIL="1", FLUXTRACK_REQUIRE_VCAN="1")
    assert r.returncode != 0


def test_no_install_without_the_flag_and_selection_counts(checkout):
    # run_tiers.py called directly (no FLUXTRACK_INSTALL_VCAN_DEPS): nothing installed even as root;
    # the skipped count follows the user's selection
    r = checkout("-k", "one")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "fake install-deps ran" not in r.stdout
    assert _total(r.stdout) == "total: 1 passed, 0 failed, 1 skipped"


def test_failing_vm_tier_fails_the_run(checkout):
    (checkout.repo / "deploy" / "vcan-vm" / "installed").touch()
    r = checkout("-q", FAKE_VM_FAIL="1", FLUXTRACK_REQUIRE_VCAN="1")
    assert r.returncode == 1
    assert _total(r.stdout) == "total: 4 passed, 1 failed, 0 skipped"
    assert (checkout.repo / "deploy" / "vcan-vm" / "vm-args").read_text().splitlines() == ["-q"]  # pytest args pass on
