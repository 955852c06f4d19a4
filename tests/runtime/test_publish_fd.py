"""`[publish]` on the FD path: `decimation` thins EST_STATE_FD rows and zenoh estimates as it
thins EST_STATE on the classic path; `fd = "on"` refuses a classic bus with one clear error."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from fluxtrack.core.errors import ConfigError
from fluxtrack.runtime.config import load_config


def _fd_frames(tr, n):
    from fluxtrack.dbc.codec import Codec

    enc = Codec.load(0).encoder("DRIVE_SAMPLE_FD")
    i_al, i_be, u = tr.i_s_ab[:, 0], tr.i_s_ab[:, 1], tr.u_s_ab
    i_b = 0.5 * (-i_al + math.sqrt(3) * i_be)
    return [(enc.frame_id, enc.encode_batch(k, [(i_al[j], i_b[j], u[j, 0], u[j, 1]) for j in range(k, min(k + 7, n))]))
            for k in range(0, n, 7)]


def _fd_rows(received):
    """(seq, w_M) of every EST_STATE_FD row received, through the codec."""
    from fluxtrack.dbc.codec import Codec

    rx = Codec.load(0).receiver()
    out = []
    for m in received:
        if m.arbitration_id == rx.codec.frame_id("EST_STATE_FD"):
            r = rx.decode(m.arbitration_id, m.data, True)
            assert r.ok, r.detail
            out += [(r.values[1] + j, row[0]) for j, row in enumerate(r.rows)]
    return out


def _run(kit, serve_virtual, tr, decimation, n=1400):
    cfg = load_config()
    cfg = replace(cfg, drives=tuple(replace(d, decimation=decimation) for d in cfg.drives))
    s = serve_virtual(cfg, algorithm="stf")
    pub = kit.EstimateCollector()
    s.svc.publishers.append(pub)
    # lockstep, as the sim ECU announces it: a pause of this loaded process is no wall-clock gap
    from fluxtrack.sim_ecu.ecu import MODE_IDS

    d = s.drive(0)
    enc = d.codec.encoder("DRIVE_STATUS")
    s.ecu.send(kit.msg(enc.frame_id, enc.encode(560.0, d.T_s, 0, MODE_IDS["lockstep"], 0)))
    assert kit.wait_for(lambda: d.sup.lockstep, 5.0, step=0.0002)
    for i, (fid, data) in enumerate(_fd_frames(tr, n)):
        s.ecu.send(kit.msg(fid, data, is_fd=True))
        # each batch processed before the next (the first may wait for run_batch's compiled kernel)
        assert kit.wait_for(lambda: d.sup.samples == min(7 * (i + 1), n), 120.0 if i == 0 else 10.0, step=0.0002)
    assert kit.wait_for(lambda: s.drive(0).sup.samples == n)
    s.drain()
    return pub.estimates, _fd_rows(s.received), s.drive(0).sup


def test_decimation_is_honoured_on_the_fd_path(kit, serve_virtual, im_trajectory):
    full, rows_full, sup_full = _run(kit, serve_virtual, im_trajectory, 1)
    dec, rows_dec, sup_dec = _run(kit, serve_virtual, im_trajectory, 3)
    assert len(full) == 1400 and sup_full.published > 1000
    # zenoh: every 3rd estimate (the 3rd, 6th, ... sample), the same values as undecimated
    assert [e.seq for e in dec] == [e.seq for e in full][2::3]
    assert [e.w_M for e in dec] == [e.w_M for e in full][2::3]
    # CAN: EST_STATE_FD rows only for those samples, each the estimate of its SEQ
    want = {e.seq: e.w_M for e in full[2::3] if e.state.name in ("CONVERGING", "VALID")}
    assert [seq for seq, _ in rows_dec] == sorted(want)
    assert all(abs(w - want[seq]) <= 1e-6 for seq, w in rows_dec)
    assert len(rows_full) == sup_full.published and len(rows_dec) == sup_dec.published
    assert sup_dec.published + sup_dec.suppressed == len(dec)


def test_fd_on_needs_a_can_fd_bus(kit, tmp_path, capsys):
    from fluxtrack.cli import main
    from fluxtrack.runtime.config import DEFAULT_CONFIG, apply_overrides
    from fluxtrack.runtime.loop import Service

    on = tmp_path / "on.toml"
    text = DEFAULT_CONFIG.read_text()
    assert 'fd       = "auto"' in text
    on.write_text(text.replace('fd       = "auto"', 'fd       = "on"'))
    cfg = apply_overrides(load_config(on), bus={"interface": "virtual", "channel": "fd-on"})
    with pytest.raises(ConfigError, match=r'publish.fd = "on" needs a CAN FD bus'):
        Service(cfg)
    assert main(["serve", "--config", str(on), "-i", "virtual", "-c", "fd-on", "--no-zenoh", "--duration", "0.01"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and 'publish.fd = "on" needs a CAN FD bus' in err
    # with --fd it starts (and stops after its duration)
    assert main(["serve", "--config", str(on), "-i", "virtual", "-c", "fd-on", "--fd", "--no-zenoh",
                 "--duration", "0.05"]) == 0
