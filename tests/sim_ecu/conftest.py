"""The `netns_bus` fixture of tests/service/conftest.py (a private network namespace for
udp_multicast between real processes), shared here rather than duplicated: loaded by path,
as the importlib import mode does not make conftest modules importable."""

from __future__ import annotations

import importlib.util
from pathlib import Path

_path = Path(__file__).resolve().parents[1] / "service" / "conftest.py"
_spec = importlib.util.spec_from_file_location("_fluxtrack_service_conftest", _path)
_svc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_svc)

netns_bus = _svc.netns_bus
UDP_CHANNEL = _svc.UDP_CHANNEL
