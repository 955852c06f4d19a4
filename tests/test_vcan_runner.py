"""Host-tier tests of the QEMU vcan runner (deploy/vcan-vm): its pure parts, and run.py
driven end to end against fake "qemu" commands (hanging, passing, failing, crashing)."""
from __future__ import annotations

import gzip
import importlib.util
import os
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

VM_DIR = Path(__file__).resolve().parents[1] / "deploy" / "vcan-vm"
RUN_PY = VM_DIR / "run.py"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"vcan_vm_{name}", VM_DIR / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


build = _load("build")
run = _load("run")

APT_CACHE_SEARCH = """\
linux-image-6.1.0-47-amd64-unsigned - Linux 6.1 for 64-bit PCs
linux-image-6.1.0-47-cloud-amd64-unsigned - Linux 6.1 for x86-64 cloud
linux-image-6.1.0-50-amd64-dbg - Debug symbols for linux-image-6.1.0-50-amd64
linux-image-6.1.0-50-amd64-unsigned - Linux 6.1 for 64-bit PCs
linux-image-6.1.0-50-rt-amd64-unsigned - Linux 6.1 for 64-bit PCs, PREEMPT_RT
linux-image-6.1.0-58-amd64-unsigned - Linux 6.1 for 64-bit PCs
linux-image-6.12.9+deb12-amd64-unsigned - Linux 6.12 for 64-bit PCs
linux-image-6.12.118+deb12-amd64-unsigned - Linux 6.12 for 64-bit PCs
linux-image-6.12.118+deb12-cloud-amd64-unsigned - Linux 6.12 for x86-64 cloud
linux-image-6.12.118+deb12-rt-amd64-unsigned - Linux 6.12 for 64-bit PCs, PREEMPT_RT
linux-image-6.12-amd64 - Linux for 64-bit PCs (meta-package)
linux-image-amd64 - Linux for 64-bit PCs (meta-package)
linux-image-6.1.0-58-amd64 - Linux 6.1 for 64-bit PCs (signed)
"""


# --------------------------------------------------------------------------- build.py
def test_kernel_selection_newest_generic_unsigned_first():
    c = build.parse_kernel_candidates(APT_CACHE_SEARCH)
    assert c == [
        "linux-image-6.12.118+deb12-amd64-unsigned",
        "linux-image-6.12.9+deb12-amd64-unsigned",   # numeric, not lexical, ordering
        "linux-image-6.1.0-58-amd64-unsigned",
        "linux-image-6.1.0-50-amd64-unsigned",
        "linux-image-6.1.0-47-amd64-unsigned",
    ]
    assert not any("cloud" in n or "rt-" in n or "dbg" in n for n in c)


def test_kernel_selection_empty_and_version_names():
    assert build.parse_kernel_candidates("") == []
    assert build.parse_kernel_candidates("linux-image-cloud-amd64 - meta\n") == []
    assert build.kernel_version_of("linux-image-6.1.0-58-amd64-unsigned") == "6.1.0-58-amd64"
    assert build.kernel_version_of("linux-image-6.12.118+deb12-amd64-unsigned") == "6.12.118+deb12-amd64"


def test_modinfo_depends_and_names():
    ko = b"\x7fELF....\x00license=GPL\x00depends=can-dev,can\x00intree=Y\x00name=vcan\x00"
    assert build.modinfo_depends(ko) == ["can_dev", "can"]
    assert build.modinfo_depends(b"\x00depends=\x00name=can\x00") == []
    assert build.module_name(Path("x/can-raw.ko.xz")) == "can_raw"
    assert build.module_name(Path("x/9pnet_virtio.ko")) == "9pnet_virtio"


def test_resolve_modules_orders_dependencies_first_and_skips_builtins():
    deps = {"9p": ["netfs", "9pnet"], "9pnet_virtio": ["9pnet", "virtio_ring"], "9pnet": [],
            "netfs": [], "virtio_ring": [], "vcan": ["can_dev"], "can_dev": [], "can_raw": ["can"],
            "can": []}
    index = {k: Path(k) for k in deps}
    order = build.resolve_modules(["virtio_pci", "9pnet_virtio", "9p", "can_raw", "vcan"], index,
                                  lambda n: deps[n])
    assert "virtio_pci" not in order  # not a module: built in
    assert sorted(order) == sorted(deps)
    assert order[0] == "virtio_ring"  # PREFERRED_FIRST
    for mod, ds in deps.items():
        for d in ds:
            assert order.index(d) < order.index(mod), (d, mod)
    with pytest.raises(KeyError):
        build.resolve_modules(["vcan"], {"vcan": Path("vcan")}, lambda n: deps[n])


def _parse_newc(data: bytes) -> dict:
    out, off = {}, 0
    while True:
        assert data[off:off + 6] == b"070701"
        f = [int(data[off + 6 + 8 * i: off + 14 + 8 * i], 16) for i in range(13)]
        mode, size, namesize = f[1], f[6], f[11]
        off += 110
        name = data[off:off + namesize - 1].decode()
        off = (off + namesize + 3) & ~3
        if name == "TRAILER!!!":
            return out
        out[name] = (mode, data[off:off + size], (f[9], f[10]))
        off = (off + size + 3) & ~3


def test_initramfs_is_valid_newc_with_init_modules_and_console():
    img = build.build_initramfs([("can", b"CANKO"), ("vcan", b"VCANKO!")], b"#!/bin/busybox sh\n", b"BB")
    entries = _parse_newc(gzip.decompress(img))
    assert entries["init"][1] == b"#!/bin/busybox sh\n" and entries["init"][0] & 0o111
    assert entries["bin/busybox"][1] == b"BB"
    assert entries["lib/modules/vcan.ko"][1] == b"VCANKO!"
    assert entries["lib/modules/order"][1] == b"can\nvcan\n"
    mode, _, rdev = entries["dev/console"]
    assert stat.S_ISCHR(mode) and rdev == (5, 1)
    assert stat.S_ISDIR(entries["host"][0])


def test_init_script_uses_readonly_root_and_guest_pseudo_filesystems():
    init = (VM_DIR / "init").read_text()
    for needle in ("hostroot /host", ",ro,", "mount -t proc proc /host/proc",
                   "mount -t sysfs sysfs /host/sys", "tmpfs /host/tmp", "type vcan", "mtu 72",
                   'chroot /host /bin/sh "$RUNDIR/guest.sh"', "poweroff -f", "FLUXTRACK-VM-RESULT"):
        assert needle in init, needle


# --------------------------------------------------------------------------- run.py pure parts
def test_qemu_command_has_no_network_and_readonly_root():
    cmd = run.qemu_command(qemu="q", kernel="/k", initrd="/i", rw_dir="/c/rw", run_id="r1")
    assert cmd[cmd.index("-nic") + 1] == "none"
    assert cmd[cmd.index("-cpu") + 1] == "max"
    assert cmd[cmd.index("-accel") + 1] == "tcg"
    assert "-no-reboot" in cmd
    append = cmd[cmd.index("-append") + 1]
    assert "fxt_rw=/c/rw" in append and "fxt_run=r1" in append and "panic=-1" in append
    shares = [cmd[i + 1] for i, a in enumerate(cmd) if a == "-virtfs"]
    assert any("path=/," in s and "mount_tag=hostroot" in s and "readonly=on" in s for s in shares)
    assert any("path=/c/rw," in s and "mount_tag=fxtrw" in s and "readonly" not in s for s in shares)
    with pytest.raises(ValueError):
        run.qemu_command(qemu="q", kernel="/k", initrd="/i", rw_dir="/c/with space", run_id="r")


def test_default_test_path_added_only_without_paths(tmp_path):
    (tmp_path / "tests" / "vcan").mkdir(parents=True)
    (tmp_path / "tests" / "vcan" / "test_x.py").write_text("")
    repo = str(tmp_path)
    assert run.with_default_paths([], repo) == ["tests/vcan"]
    assert run.with_default_paths(["-x", "-k", "fd"], repo) == ["-x", "-k", "fd", "tests/vcan"]
    assert run.with_default_paths(["tests/vcan/test_x.py::test_a"], repo) == ["tests/vcan/test_x.py::test_a"]


def test_warm_command_default_override_and_off():
    default = run.warm_command(None, "/venv/bin/python")
    assert default.startswith("/venv/bin/python ") and default.endswith("deploy/vcan-vm/warm_numba.py")
    assert run.warm_command("make warm", "/p") == "make warm"
    assert run.warm_command("", "/p") is None and run.warm_command(None, "/p", no_warm=True) is None


def test_exit_code_mapping():
    assert run.map_exit(0) == run.EXIT_PASS == 0
    assert run.map_exit(1) == run.map_exit(5) == run.map_exit(2) == run.EXIT_FAIL == 1
    assert run.map_exit(5, user_selection=True) == 0   # e.g. "-k estimator" selects no vcan test
    assert run.map_exit(1, user_selection=True) == 1
    assert run.map_exit(None) == run.map_exit(125) == run.EXIT_INFRA == 2
    assert run.EXIT_PREREQ == 3


def test_guest_script_runs_pytest_in_repo_and_reports_status(tmp_path):
    """Execute the generated script on the host with a fake python: cwd, args, env, status."""
    repo, rundir, numba = tmp_path / "repo", tmp_path / "run", tmp_path / "numba"
    repo.mkdir()
    rundir.mkdir()
    fake_py = tmp_path / "py"
    fake_py.write_text(textwrap.dedent("""\
        #!/bin/sh
        pwd > "$RUNDIR_OUT/cwd"
        for a in "$@"; do echo "$a"; done > "$RUNDIR_OUT/argv"
        env > "$RUNDIR_OUT/env"
        echo "fake pytest output"
        exit 7
    """))
    fake_py.chmod(0o755)
    script = run.guest_script(repo=str(repo), python=str(fake_py), rundir=str(rundir),
                              numba_cache=str(numba), junit=True,
                              pytest_args=["-k", "a and not b", "it's"],
                              extra_env={"RUNDIR_OUT": str(rundir)})
    (rundir / "guest.sh").write_text(script)
    r = subprocess.run(["sh", str(rundir / "guest.sh")], capture_output=True, text=True, timeout=30)
    assert r.returncode == 7
    assert run.read_exit_code(rundir) == 7
    assert "fake pytest output" in (rundir / "pytest.log").read_text()
    assert (rundir / "cwd").read_text().strip() == str(repo)
    argv = (rundir / "argv").read_text().splitlines()
    assert argv[:6] == ["-m", "pytest", "-p", "no:cacheprovider", "-m", "vcan"]
    assert f"--junitxml={rundir}/junit.xml" in argv
    assert argv[-4:] == ["-k", "a and not b", "it's", "tests/vcan"]
    env = dict(line.split("=", 1) for line in (rundir / "env").read_text().splitlines() if "=" in line)
    assert env["NUMBA_CPU_NAME"] == "generic"
    assert env["NUMBA_CACHE_DIR"] == str(numba) and not env["NUMBA_CACHE_DIR"].startswith(str(repo))
    assert env["FLUXTRACK_IN_VCAN_VM"] == "1" and env["HOME"] == "/tmp"
    assert numba.is_dir()


def test_guest_script_missing_repo_is_infra_error(tmp_path):
    script = run.guest_script(repo=str(tmp_path / "nope"), python="/bin/true", rundir=str(tmp_path),
                              numba_cache=str(tmp_path / "n"), pytest_args=[])
    r = subprocess.run(["sh", "-c", script], capture_output=True, text=True, timeout=30)
    assert r.returncode == 125 and run.map_exit(run.read_exit_code(tmp_path)) == run.EXIT_INFRA


# --------------------------------------------------------------------------- run.py end to end
FAKE_QEMU = r"""#!{python}
# fake qemu: behaviour chosen by $FAKE_QEMU_MODE; records its pid
import os, signal, sys, time
from pathlib import Path
mode = os.environ["FAKE_QEMU_MODE"]
Path(os.environ["FAKE_QEMU_PIDFILE"]).write_text(str(os.getpid()))
append = sys.argv[sys.argv.index("-append") + 1]
kv = dict(w.split("=", 1) for w in append.split() if "=" in w)
rundir = Path(kv["fxt_rw"]) / "runs" / kv["fxt_run"]
assert (rundir / "guest.sh").is_file()
print("SeaBIOS", flush=True)
boots = Path(os.environ["FAKE_QEMU_PIDFILE"] + ".boots")
n = int(boots.read_text()) + 1 if boots.exists() else 1
boots.write_text(str(n))
if mode == "bootpanic" or (mode == "bootpanic-once" and n == 1):
    print("[    1.21] Oops: int3: 0000 [#1] PREEMPT SMP NOPTI", flush=True)
    print("[    1.21] Kernel panic - not syncing: Fatal exception in interrupt", flush=True)
    sys.exit(1)
if mode == "bootpanic-once":
    mode = "pass"
print("FLUXTRACK-VM: vcan0/vcan1 up (mtu 72), uptime 1.0s", flush=True)
if mode == "hang":
    signal.pause()  # hang until the runner kills us
elif mode in ("pass", "fail"):
    rc = 0 if mode == "pass" else 1
    print("1 passed" if rc == 0 else "1 failed", flush=True)
    (rundir / "pytest.log").write_text("=== 1 failed in 0.1s ===\n" if rc else "=== 1 passed ===\n")
    (rundir / "junit.xml").write_text("<testsuites/>")
    (rundir / "exit_code").write_text(f"{{rc}}\n")
elif mode == "crash":
    print("Kernel panic - not syncing", flush=True)
    sys.exit(1)
"""


@pytest.fixture
def fake_vm(tmp_path):
    cache = tmp_path / "cache"
    kdir = cache / "kernels" / "6.1.0-99-amd64"
    kdir.mkdir(parents=True)
    (kdir / "vmlinuz").write_bytes(b"k")
    (kdir / "initrd.gz").write_bytes(b"i")
    (cache / "current").write_text("6.1.0-99-amd64\n")
    qemu = tmp_path / "fake-qemu"
    qemu.write_text(FAKE_QEMU.format(python=sys.executable))
    qemu.chmod(0o755)
    pidfile = tmp_path / "qemu.pid"

    def invoke(mode: str, *args: str, timeout: float = 60):
        env = {**os.environ, "FLUXTRACK_VM_CACHE": str(cache), "FLUXTRACK_VM_QEMU": str(qemu),
               "FAKE_QEMU_MODE": mode, "FAKE_QEMU_PIDFILE": str(pidfile)}
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, str(RUN_PY), "--python", sys.executable, "--no-warm-numba", *args],
                           capture_output=True, text=True, env=env, timeout=timeout)
        return r, time.monotonic() - t0

    invoke.cache, invoke.pidfile, invoke.tmp = cache, pidfile, tmp_path
    return invoke


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is dead for our purposes
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def test_hung_guest_is_killed_after_timeout(fake_vm):
    r, took = fake_vm("hang", "--timeout", "2", "--summary")
    assert r.returncode == run.EXIT_INFRA, r.stdout + r.stderr
    assert "TIMEOUT" in r.stdout and "qemu killed" in r.stdout
    assert took < 45  # 2 s timeout + kill; generous for a loaded machine
    assert not _alive(int(fake_vm.pidfile.read_text()))


def test_passing_guest_returns_0_and_copies_junit(fake_vm):
    junit = fake_vm.tmp / "out" / "vcan.xml"
    r, _ = fake_vm("pass", "--junitxml", str(junit))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "FLUXTRACK-VM: vcan0/vcan1 up" in r.stdout  # console streamed
    last = r.stdout.strip().splitlines()[-1]
    assert last.startswith("vcan-vm: PASS (pytest exit 0)") and "boot " in last
    assert junit.read_text() == "<testsuites/>"


def test_failing_guest_returns_1_and_summary_shows_log(fake_vm):
    r, _ = fake_vm("fail", "--summary")
    assert r.returncode == run.EXIT_FAIL
    assert "1 failed" in r.stdout and "FAIL (pytest exit 1)" in r.stdout
    assert "SeaBIOS" not in r.stdout  # --summary does not stream the console


def test_guest_without_status_is_infra_failure(fake_vm):
    r, _ = fake_vm("crash")
    assert r.returncode == run.EXIT_INFRA
    assert "without a pytest exit status" in r.stdout and "Kernel panic" in r.stdout


def test_missing_prerequisites_exit_3(fake_vm, tmp_path):
    env = {**os.environ, "FLUXTRACK_VM_CACHE": str(tmp_path / "empty"),
           "FLUXTRACK_VM_QEMU": "/nonexistent/qemu-system-x86_64"}
    r = subprocess.run([sys.executable, str(RUN_PY), "--check"], capture_output=True, text=True,
                       env=env, timeout=60)
    assert r.returncode == run.EXIT_PREREQ
    assert "PREREQUISITES MISSING" in r.stdout and "qemu" in r.stdout and "install-deps.sh" in r.stdout
    r, _ = fake_vm("pass", "--check")
    assert r.returncode == 0 and "ready" in r.stdout


def test_guest_watchdog_stops_hung_pytest_and_reports_timeout(tmp_path):
    fake_py = tmp_path / "py"
    fake_py.write_text("#!/bin/sh\necho started\nsleep 60\n")
    fake_py.chmod(0o755)
    script = run.guest_script(repo=str(tmp_path), python=str(fake_py), rundir=str(tmp_path),
                              numba_cache=str(tmp_path / "n"), pytest_args=[], guest_timeout=1)
    assert "timeout -s ABRT" in script
    t0 = time.monotonic()
    r = subprocess.run(["sh", "-c", script], capture_output=True, text=True, timeout=40)
    assert time.monotonic() - t0 < 30
    assert run.read_exit_code(tmp_path) in run.GUEST_TIMEOUT_RC
    assert run.map_exit(run.read_exit_code(tmp_path)) == run.EXIT_INFRA
    assert "started" in (tmp_path / "pytest.log").read_text()


def test_console_cleanup_strips_terminal_sequences():
    raw = "\x1bc\x1b[?7l\x1b[2J\x1b[0mSeaBIOS (version 1.16)\r\nFLUXTRACK-VM: booted\r\n"
    assert run.clean_console(raw) == "SeaBIOS (version 1.16)\nFLUXTRACK-VM: booted\n"


def test_a_guest_that_panics_in_its_boot_is_booted_again(fake_vm):
    """The emulated kernel can die in its own boot (seen in CI: an int3 Oops in sched_clock_cpu
    under TCG) before a single test ran: the runner boots it again, up to BOOT_ATTEMPTS times; a
    guest that dies after its vcan devices are up is not retried (test above)."""
    r, _ = fake_vm("bootpanic-once")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "died during boot" in r.stdout and "booting again (2 of 3)" in r.stdout
    assert int(Path(str(fake_vm.pidfile) + ".boots").read_text()) == 2
    Path(str(fake_vm.pidfile) + ".boots").unlink()
    r, _ = fake_vm("bootpanic")
    assert r.returncode == run.EXIT_INFRA
    assert int(Path(str(fake_vm.pidfile) + ".boots").read_text()) == run.BOOT_ATTEMPTS
    assert "without a pytest exit status" in r.stdout
