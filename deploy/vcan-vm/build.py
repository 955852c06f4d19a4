#!/usr/bin/env python3
"""Build the kernel + initramfs for the fluxtrack vcan test VM (stdlib only).

Steps (all cached under ``${FLUXTRACK_VM_CACHE:-/var/cache/fluxtrack/vcan-vm}``):

1. pick the newest non-cloud, non-rt amd64 *unsigned* Debian kernel image that
   apt offers (``apt-cache search``), or ``$FLUXTRACK_VM_KERNEL_PKG``;
2. ``apt-get download`` it and extract ``vmlinuz`` plus the modules needed for
   a 9p share of the host's root and for vcan, resolving module dependencies
   from each module's own ``.modinfo`` (so it works whether virtio/fscache are
   built in or modules, and whether modules are ``.ko`` or ``.ko.xz``);
3. build ``initrd.gz`` (newc cpio written here, no cpio binary needed) with
   static busybox, the decompressed modules, a load-order file and ``init``;
4. record the kernel version in ``$CACHE/current`` for run.py.

Re-running is cheap: nothing is downloaded if the kernel version is cached, and
the initramfs is rebuilt only when ``init``/this script/busybox change.
"""
from __future__ import annotations

import argparse
import gzip
import hashlib
import io
import lzma
import os
import re
import shutil
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEFAULT_CACHE = "/var/cache/fluxtrack/vcan-vm"

# Modules we need; their dependencies are resolved from .modinfo.  A root that
# is not a module must be built in (checked against the kernel config).
ROOT_MODULES = [
    # virtio transport + 9p share of the host root
    ("virtio_pci", "CONFIG_VIRTIO_PCI"),
    ("9pnet_virtio", "CONFIG_NET_9P_VIRTIO"),
    ("9p", "CONFIG_9P_FS"),
    # SocketCAN
    ("can_raw", "CONFIG_CAN_RAW"),
    ("vcan", "CONFIG_CAN_VCAN"),
]
# Soft ordering hints (softdeps are not in "depends="): load these first when present.
PREFERRED_FIRST = ["virtio", "virtio_ring", "virtio_pci_modern_dev", "virtio_pci_legacy_dev"]

_PKG_RE = re.compile(r"^linux-image-(?P<ver>\d+\.\d+(?:\.\d+)?(?:-\d+)?(?:\+[a-z0-9]+)?)-amd64-unsigned$")


def cache_dir() -> Path:
    return Path(os.environ.get("FLUXTRACK_VM_CACHE") or DEFAULT_CACHE)


def log(msg: str) -> None:
    print(f"[vcan-vm build] {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- kernel selection
def _version_key(ver: str) -> tuple:
    """'6.12.118+deb12' -> (6, 12, 118); '6.1.0-58' -> (6, 1, 0, 58)."""
    return tuple(int(x) for x in re.findall(r"\d+", ver.split("+", 1)[0]))


def parse_kernel_candidates(apt_cache_search_output: str) -> list[str]:
    """Return amd64 unsigned generic kernel image package names, newest first.

    Excludes cloud, rt, dbg and meta packages.
    """
    names = []
    for line in apt_cache_search_output.splitlines():
        name = line.split(" - ", 1)[0].strip()
        m = _PKG_RE.match(name)
        if not m:
            continue  # cloud-amd64 / rt-amd64 / -dbg / meta packages don't match
        names.append((_version_key(m.group("ver")), name))
    names.sort(reverse=True)
    return [n for _, n in names]


def select_kernel_package() -> list[str]:
    override = os.environ.get("FLUXTRACK_VM_KERNEL_PKG")
    if override:
        return [override]
    out = subprocess.run(
        ["apt-cache", "search", "--names-only", r"^linux-image-.*-amd64-unsigned$"],
        check=True, capture_output=True, text=True,
    ).stdout
    cands = parse_kernel_candidates(out)
    if not cands:
        raise SystemExit("no linux-image-*-amd64-unsigned package known to apt (run apt-get update?)")
    return cands


# --------------------------------------------------------------------------- modules
def read_module_bytes(path: Path) -> bytes:
    data = path.read_bytes()
    if path.name.endswith(".xz"):
        return lzma.decompress(data)
    if path.name.endswith(".zst"):
        return subprocess.run(["zstd", "-dc", str(path)], check=True, capture_output=True).stdout
    if path.name.endswith(".gz"):
        return gzip.decompress(data)
    return data


def modinfo_depends(ko: bytes) -> list[str]:
    """Dependencies listed in a module's .modinfo ("depends=a,b")."""
    m = re.search(rb"(?:^|\x00)depends=([^\x00]*)\x00", ko)
    if not m or not m.group(1):
        return []
    return [d.decode().replace("-", "_") for d in m.group(1).split(b",") if d]


def module_name(path: Path) -> str:
    n = path.name
    for suf in (".ko.xz", ".ko.zst", ".ko.gz", ".ko"):
        if n.endswith(suf):
            n = n[: -len(suf)]
            break
    return n.replace("-", "_")


def index_modules(moddir: Path) -> dict[str, Path]:
    idx = {}
    for p in moddir.rglob("*.ko*"):
        if re.search(r"\.ko(\.xz|\.zst|\.gz)?$", p.name):
            idx[module_name(p)] = p
    return idx


def resolve_modules(roots: list[str], index: dict[str, Path], depends_of) -> list[str]:
    """Topologically ordered list (dependencies first) of modules for ``roots``.

    ``depends_of(name) -> list[str]``.  Roots not in the index are skipped (built in).
    """
    order: list[str] = []
    seen: set[str] = set()

    def visit(name: str, stack: tuple = ()) -> None:
        if name in seen:
            return
        if name in stack:
            raise ValueError(f"module dependency cycle: {stack + (name,)}")
        if name not in index:
            raise KeyError(f"module {name} required but not found")
        for dep in depends_of(name):
            visit(dep, stack + (name,))
        seen.add(name)
        order.append(name)

    for pre in PREFERRED_FIRST:
        if pre in index:
            visit(pre)
    for r in roots:
        if r in index:
            visit(r)
    return order


# --------------------------------------------------------------------------- cpio / initramfs
class Cpio:
    """Minimal newc cpio writer (enough for an initramfs)."""

    def __init__(self) -> None:
        self.buf = io.BytesIO()
        self.ino = 1

    def _hdr(self, name: str, mode: int, size: int, rdev: tuple = (0, 0), nlink: int = 1) -> None:
        nb = name.encode() + b"\x00"
        fields = [self.ino, mode, 0, 0, nlink, 0, size, 0, 0, rdev[0], rdev[1], len(nb), 0]
        self.ino += 1
        self.buf.write(b"070701" + b"".join(b"%08x" % f for f in fields) + nb)
        self._pad()

    def _pad(self) -> None:
        self.buf.write(b"\x00" * (-self.buf.tell() % 4))

    def dir(self, name: str, perm: int = 0o755) -> None:
        self._hdr(name, 0o040000 | perm, 0, nlink=2)

    def file(self, name: str, data: bytes, perm: int = 0o644) -> None:
        self._hdr(name, 0o100000 | perm, len(data))
        self.buf.write(data)
        self._pad()

    def chardev(self, name: str, major: int, minor: int, perm: int = 0o600) -> None:
        self._hdr(name, 0o020000 | perm, 0, rdev=(major, minor))

    def finish(self) -> bytes:
        self.ino = 0
        self._hdr("TRAILER!!!", 0, 0)
        return self.buf.getvalue()


def is_static_elf(path: Path) -> bool:
    data = path.read_bytes()
    if data[:4] != b"\x7fELF" or data[4] != 2:
        return False
    phoff, = struct.unpack_from("<Q", data, 0x20)
    phentsize, phnum = struct.unpack_from("<HH", data, 0x36)
    for i in range(phnum):
        p_type, = struct.unpack_from("<I", data, phoff + i * phentsize)
        if p_type == 3:  # PT_INTERP
            return False
    return True


def find_busybox() -> Path:
    for cand in (os.environ.get("FLUXTRACK_VM_BUSYBOX"), "/bin/busybox", "/usr/bin/busybox"):
        if cand and Path(cand).is_file():
            p = Path(cand)
            if is_static_elf(p):
                return p
            raise SystemExit(f"{p} is not statically linked: apt-get install busybox-static")
    raise SystemExit("busybox not found: apt-get install busybox-static")


def build_initramfs(modules: list[tuple[str, bytes]], init_script: bytes, busybox: bytes) -> bytes:
    c = Cpio()
    for d in ("bin", "sbin", "dev", "proc", "sys", "host", "tmp", "lib", "lib/modules"):
        c.dir(d)
    c.chardev("dev/console", 5, 1)
    c.chardev("dev/null", 1, 3, 0o666)
    c.file("bin/busybox", busybox, 0o755)
    c.file("init", init_script, 0o755)
    for name, data in modules:
        c.file(f"lib/modules/{name}.ko", data)
    c.file("lib/modules/order", "".join(f"{n}\n" for n, _ in modules).encode())
    return gzip.compress(c.finish(), compresslevel=6, mtime=0)


# --------------------------------------------------------------------------- main build
def kernel_config(root: Path, kver: str) -> dict[str, str]:
    cfg = {}
    p = root / "boot" / f"config-{kver}"
    if p.exists():
        for line in p.read_text().splitlines():
            if line.startswith("CONFIG_") and "=" in line:
                k, v = line.split("=", 1)
                cfg[k] = v
    return cfg


def fetch_kernel(pkgs: list[str], workdir: Path) -> tuple[str, Path]:
    """Download the first downloadable package; return (pkg, extracted root)."""
    last_err = ""
    for pkg in pkgs[:3]:
        dl = workdir / "dl"
        shutil.rmtree(dl, ignore_errors=True)
        dl.mkdir(parents=True)
        os.chmod(dl, 0o777)  # lets apt's _apt user write there (avoids a warning)
        log(f"apt-get download {pkg}")
        r = subprocess.run(["apt-get", "download", "-q", pkg], cwd=dl, capture_output=True, text=True)
        debs = list(dl.glob("*.deb"))
        if r.returncode == 0 and debs:
            root = workdir / "root"
            shutil.rmtree(root, ignore_errors=True)
            subprocess.run(["dpkg-deb", "-x", str(debs[0]), str(root)], check=True)
            return pkg, root
        last_err = (r.stderr or r.stdout).strip()
        log(f"download of {pkg} failed: {last_err}")
    raise SystemExit(f"could not download a kernel package: {last_err}")


def kernel_version_of(pkg: str) -> str:
    m = re.match(r"^linux-image-(.+)-unsigned$", pkg)
    return m.group(1) if m else pkg.removeprefix("linux-image-")


def build(force: bool = False) -> Path:
    cache = cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    try:
        pkgs = select_kernel_package()
    except (SystemExit, OSError, subprocess.CalledProcessError) as e:
        cur = cache / "current"
        kver = cur.read_text().strip() if cur.is_file() else ""
        if kver and (cache / "kernels" / kver / "vmlinuz").is_file() \
                and (cache / "kernels" / kver / "initrd.gz").is_file():
            log(f"kernel lookup failed ({e}); keeping cached kernel {kver}")
            print(cache / "kernels" / kver)
            return cache / "kernels" / kver
        raise
    kver = kernel_version_of(pkgs[0])
    kdir = cache / "kernels" / kver
    init_src = (HERE / "init").read_bytes()
    busybox = find_busybox()
    stamp_src = hashlib.sha256(init_src + (HERE / "build.py").read_bytes()
                               + busybox.read_bytes()).hexdigest()[:16]
    stamp = kdir / "stamp"
    if not force and stamp.exists() and stamp.read_text().strip() == stamp_src \
            and (kdir / "vmlinuz").exists() and (kdir / "initrd.gz").exists():
        log(f"up to date: {kdir}")
    else:
        modcache = kdir / "modules"
        if force or not (kdir / "vmlinuz").exists() or not (modcache / "order").exists():
            with tempfile.TemporaryDirectory(dir=cache, prefix="build-") as td:
                pkg, root = fetch_kernel(pkgs, Path(td))
                kver = kernel_version_of(pkg)
                kdir = cache / "kernels" / kver
                modcache = kdir / "modules"
                kdir.mkdir(parents=True, exist_ok=True)
                vmlinuz = next((root / "boot").glob("vmlinuz-*"))
                shutil.copyfile(vmlinuz, kdir / "vmlinuz.tmp")
                os.replace(kdir / "vmlinuz.tmp", kdir / "vmlinuz")
                kv_dir = next((root / "lib" / "modules").iterdir())
                index = index_modules(kv_dir)
                cfg = kernel_config(root, kv_dir.name)
                blobs: dict[str, bytes] = {}

                def deps(name: str) -> list[str]:
                    if name not in blobs:
                        blobs[name] = read_module_bytes(index[name])
                    return modinfo_depends(blobs[name])

                for name, opt in ROOT_MODULES:
                    if name not in index and cfg.get(opt) != "y":
                        raise SystemExit(f"kernel {kver}: {name} is neither a module nor built in ({opt})")
                order = resolve_modules([n for n, _ in ROOT_MODULES], index, deps)
                shutil.rmtree(modcache, ignore_errors=True)
                modcache.mkdir(parents=True)
                for n in order:
                    (modcache / f"{n}.ko").write_bytes(blobs.get(n) or read_module_bytes(index[n]))
                (modcache / "order").write_text("".join(f"{n}\n" for n in order))
                (kdir / "package").write_text(pkg + "\n")
                log(f"kernel {kver}: modules {' '.join(order)}")
        order = (modcache / "order").read_text().split()
        mods = [(n, (modcache / f"{n}.ko").read_bytes()) for n in order]
        initrd = build_initramfs(mods, init_src, busybox.read_bytes())
        (kdir / "initrd.gz.tmp").write_bytes(initrd)
        os.replace(kdir / "initrd.gz.tmp", kdir / "initrd.gz")
        stamp.write_text(stamp_src + "\n")
        log(f"built {kdir}/initrd.gz ({len(initrd) // 1024} KiB)")
    (cache / "current.tmp").write_text(kver + "\n")
    os.replace(cache / "current.tmp", cache / "current")
    print(kdir)
    return kdir


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--force", action="store_true", help="re-download and rebuild")
    ap.add_argument("--print-candidates", action="store_true", help="list kernel packages, newest first")
    a = ap.parse_args(argv)
    if a.print_candidates:
        print("\n".join(select_kernel_package()))
        return 0
    build(force=a.force)
    return 0


if __name__ == "__main__":
    sys.exit(main())
