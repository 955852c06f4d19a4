"""Run every test tier and say plainly which ran, which were skipped, and why.

Tiers:
  host   everything not marked `vcan` (unit, physics, estimators, virtual and udp_multicast buses)
  vcan   the SocketCAN tier: directly when vcan0 exists or can be created, else inside the
         QEMU microVM of deploy/vcan-vm when qemu and the cached kernel are there.

A tier that did not run counts its tests as skipped (the vcan tests are counted by collecting
them), so the last line, "total: N passed, N failed, N skipped", always covers every test.

Where neither vcan0 nor the VM is there: as root with FLUXTRACK_INSTALL_VCAN_DEPS=1 (set by
`./run.sh test`) deploy/vcan-vm/install-deps.sh installs the VM and the tier runs; without
root one line says what to run. FLUXTRACK_VCAN_DIRECT=0 skips the direct attempt (VM only).

Exit status is non-zero when any tier that ran failed, and, with FLUXTRACK_REQUIRE_VCAN=1
(.ci/run), when the vcan tier did not run.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VM_DIR = ROOT / "deploy" / "vcan-vm"
VM_RUNNER = VM_DIR / "run.py"
VM_INSTALL = VM_DIR / "install-deps.sh"
EXIT_PREREQ = 3  # deploy/vcan-vm/run.py: prerequisites missing
INSTALL_HINT = "sudo bash deploy/vcan-vm/install-deps.sh, then ./run.sh test again"


@dataclass
class TierResult:
    name: str
    ran: bool
    status: str  # "passed", "failed", "skipped"
    why: str = ""
    passed: int = 0
    failed: int = 0
    skipped: int = 0


def junit_counts(path: Path) -> tuple[int, int, int]:
    """(passed, failed, skipped) from a pytest junit XML file."""
    root = ET.parse(path).getroot()
    suites = [root] if root.tag == "testsuite" else list(root.iter("testsuite"))
    total = failed = skipped = 0
    for s in suites:
        total += int(s.get("tests", 0))
        failed += int(s.get("failures", 0)) + int(s.get("errors", 0))
        skipped += int(s.get("skipped", 0))
    return total - failed - skipped, failed, skipped


def run_pytest(name: str, cmd: list[str], junit: Path, env: dict[str, str] | None = None) -> TierResult:
    print(f"\n===== tier {name}: {' '.join(cmd)}", flush=True)
    rc = subprocess.call(cmd, cwd=ROOT, env=env)
    if not junit.exists():
        return TierResult(name, True, "failed", f"no test report (exit {rc})", failed=1)
    p, f, s = junit_counts(junit)
    if rc == 5 and p + f == 0:  # pytest: no tests collected
        return TierResult(name, True, "failed", "no tests collected", failed=1)
    ok = rc == 0
    return TierResult(name, True, "passed" if ok else "failed", "" if ok else f"pytest exit {rc}", p, f or (0 if ok else 1), s)


def _flag(name: str) -> bool:
    return os.environ.get(name, "") not in ("", "0")


def count_tests(py: str, args: list[str]) -> int:
    """How many tests `pytest args` would run, by collecting them (no test runs)."""
    r = subprocess.run([py, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", *args],
                       cwd=ROOT, capture_output=True, text=True)
    return sum(1 for line in r.stdout.splitlines() if "::" in line and not line.startswith(" "))


def vcan_available() -> tuple[bool, str]:
    if os.environ.get("FLUXTRACK_VCAN_DIRECT") == "0":
        return False, "direct vcan disabled (FLUXTRACK_VCAN_DIRECT=0)"
    if Path("/sys/class/net/vcan0").exists():
        return True, "vcan0 exists"
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return False, "no vcan0, and creating one needs root and iproute2"
    if shutil.which("modprobe"):
        subprocess.call(["modprobe", "vcan"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    made = subprocess.call(["ip", "link", "add", "dev", "vcan0", "type", "vcan"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) == 0
    if not made:
        return False, "the kernel has no vcan support (ip link add type vcan failed)"
    subprocess.call(["ip", "link", "set", "vcan0", "mtu", "72"])
    subprocess.call(["ip", "link", "set", "vcan0", "up"])
    return True, "created vcan0"


def vm_ready(py: str) -> bool:
    return subprocess.call([py, str(VM_RUNNER), "--python", py, "--check"], cwd=ROOT,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) == 0


def install_vm(why: str) -> str | None:
    """Install the VM's prerequisites when we may (root, FLUXTRACK_INSTALL_VCAN_DEPS=1); None
    when done, else the one line that says why not / what to run."""
    if not _flag("FLUXTRACK_INSTALL_VCAN_DEPS"):
        return f"{why}; VM prerequisites missing: run {INSTALL_HINT}"
    if os.geteuid() != 0:
        return f"{why}; the VM is not installed and installing it needs root: run {INSTALL_HINT}"
    print(f"run_tiers: installing the vcan tier's VM ({VM_INSTALL.relative_to(ROOT)})", flush=True)
    rc = subprocess.call(["bash", str(VM_INSTALL)], cwd=ROOT)
    if rc != 0:
        return f"{why}; {VM_INSTALL.relative_to(ROOT)} failed (exit {rc})"
    return None


def run_vm_tier(py: str, why: str, argv: list[str]) -> TierResult:
    """The vcan tier in the QEMU VM, installed first when it is missing and we may."""
    if not vm_ready(py):
        problem = install_vm(why)
        if problem is not None:
            print(f"\n===== tier vcan not run: {problem}", flush=True)
            return TierResult("vcan", False, "skipped", problem)
    junit = ROOT / ".vm-results" / "vcan.xml"
    junit.unlink(missing_ok=True)
    print(f"\n===== tier vcan (QEMU VM, because {why})", flush=True)
    rc = subprocess.call([py, str(VM_RUNNER), "--python", py, "--junitxml", str(junit), "--", *argv], cwd=ROOT)
    if rc == EXIT_PREREQ:
        return TierResult("vcan", False, "skipped", f"{why}; VM prerequisites missing (see above; run {INSTALL_HINT})")
    if junit.exists():
        p, f, s = junit_counts(junit)
        return TierResult("vcan", True, "passed" if rc == 0 else "failed",
                          "in QEMU VM" if rc == 0 else f"in QEMU VM, runner exit {rc}", p, f or (0 if rc == 0 else 1), s)
    return TierResult("vcan", True, "failed", f"QEMU VM runner exit {rc}, no test report", failed=1)


def main(argv: list[str]) -> int:
    py = sys.executable
    results: list[TierResult] = []
    with tempfile.TemporaryDirectory(prefix="fluxtrack-tiers-") as tmp:
        junit = Path(tmp) / "host.xml"
        results.append(run_pytest("host", [py, "-m", "pytest", "-m", "not vcan", f"--junitxml={junit}", *argv], junit))

        ok, why = vcan_available()
        if ok:
            junit = Path(tmp) / "vcan.xml"
            r = run_pytest("vcan", [py, "-m", "pytest", "-m", "vcan", "tests/vcan", f"--junitxml={junit}", *argv], junit)
            r.why = r.why or f"direct ({why})"
            results.append(r)
        elif VM_RUNNER.exists():
            results.append(run_vm_tier(py, why, argv))
        else:
            results.append(TierResult("vcan", False, "skipped", f"{why}; no VM runner"))
        vcan = results[-1]
        if not vcan.ran:  # its tests count as skipped, not as nothing
            vcan.skipped = count_tests(py, ["-m", "vcan", "tests/vcan", *argv])

    print("\n===== tiers")
    for r in results:
        counts = f"{r.passed} passed, {r.failed} failed, {r.skipped} skipped"
        if not r.ran:
            counts = f"not run: {r.skipped} skipped"
        print(f"  {r.name:5s} {r.status:8s} {counts}  {r.why}")
    total_p = sum(r.passed for r in results)
    total_f = sum(r.failed for r in results)
    total_s = sum(r.skipped for r in results)
    print(f"total: {total_p} passed, {total_f} failed, {total_s} skipped")
    if _flag("FLUXTRACK_REQUIRE_VCAN") and not vcan.ran:
        print("run_tiers: error: the vcan tier did not run and FLUXTRACK_REQUIRE_VCAN=1", flush=True)
        return 1
    return 1 if any(r.status == "failed" for r in results) else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
