"""Run every test tier and say plainly which ran, which were skipped, and why.

Tiers:
  host   everything not marked `vcan` (unit, physics, estimators, virtual and udp_multicast buses)
  vcan   the SocketCAN tier: directly when vcan0 exists or can be created, else inside the
         QEMU microVM of deploy/vcan-vm when qemu and the cached kernel are there.

Exit status is non-zero when any tier that ran failed. The last line is the combined
"N passed, N failed, N skipped" count over all tiers.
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
VM_RUNNER = ROOT / "deploy" / "vcan-vm" / "run.py"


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


def vcan_available() -> tuple[bool, str]:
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
            junit = ROOT / ".vm-results" / "vcan.xml"
            junit.unlink(missing_ok=True)
            print(f"\n===== tier vcan (QEMU VM, because {why})", flush=True)
            rc = subprocess.call([py, str(VM_RUNNER), "--python", py, "--junitxml", str(junit), "--", *argv], cwd=ROOT)
            if rc == 3:
                results.append(TierResult("vcan", False, "skipped", f"{why}; VM prerequisites missing (see above; deploy/vcan-vm/install-deps.sh installs them)"))
            elif junit.exists():
                p, f, s = junit_counts(junit)
                results.append(TierResult("vcan", True, "passed" if rc == 0 else "failed",
                                          "in QEMU VM" if rc == 0 else f"in QEMU VM, runner exit {rc}", p, f or (0 if rc == 0 else 1), s))
            else:
                results.append(TierResult("vcan", True, "failed", f"QEMU VM runner exit {rc}, no test report", failed=1))
        else:
            results.append(TierResult("vcan", False, "skipped", f"{why}; no VM runner"))

    print("\n===== tiers")
    for r in results:
        counts = f"{r.passed} passed, {r.failed} failed, {r.skipped} skipped" if r.ran else "not run"
        print(f"  {r.name:5s} {r.status:8s} {counts}  {r.why}")
    total_p = sum(r.passed for r in results)
    total_f = sum(r.failed for r in results)
    total_s = sum(r.skipped for r in results)
    print(f"total: {total_p} passed, {total_f} failed, {total_s} skipped")
    return 1 if any(r.status == "failed" for r in results) else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
