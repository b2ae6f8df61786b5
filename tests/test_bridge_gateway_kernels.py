"""The gateway's compiled-kernel cycle (``GatewayConfig.kernels=True``, the default on the CPU)
against its torch cycle (``kernels=False``): the same real MAVLink bytes from the SITL's state
machines through both, every cycle's fields compared (fusion, median, baseline, residual flags,
scores, suspects, verdict). Adversarial inputs: liars under the paper's bias, colluding liars
(a second cluster), a liar majority (no trustworthy majority), lost and missing reports, and
NaN / absurd claims injected into the bytes."""

import math

import numpy as np
import pytest
import torch

from agents.consensus import kernels as K
from bridge.gateway import Gateway, GatewayConfig
from bridge.links import Decoder, dialect
from sim.attacks import AttackConfig, BiasAttack
from sim.sitl import SitlConfig, Swarm

pytestmark = pytest.mark.skipif(not K.available(), reason="numba not installed")

m = dialect()


def _wire(cfg: SitlConfig, cycles: int, seed: int, poison: float = 0.0, drop: float = 0.0):
    """(t, decoded msg) of ``cycles`` report cycles; ``poison``: share of peer-report entries set to NaN / 1e30,
    ``drop``: share of messages lost (both drawn from ``seed``)."""
    rng = np.random.default_rng(seed)
    sw = Swarm(cfg)
    encs = [m.MAVLink(None, srcSystem=i + 1, srcComponent=1) for i in range(cfg.n_vehicles)]
    dec = Decoder()
    out = []
    dt = 1.0 / cfg.peer_report_rate_hz / 2
    for k in range(2 * cycles):
        t = k * dt
        for i, msg in sw.tick(t):
            if drop and rng.random() < drop:
                continue
            if poison and msg.get_type() == "SWARM_PEER_REPORT":
                for f in ("north_m", "east_m", "down_m"):
                    vals = list(getattr(msg, f))
                    for j in range(msg.count):
                        u = rng.random()
                        if u < poison / 2:
                            vals[j] = math.nan
                        elif u < poison:
                            vals[j] = 1e30
                    setattr(msg, f, vals)
            data = bytes(msg.pack(encs[i]))
            encs[i].seq = (encs[i].seq + 1) % 256
            out.extend((t, d) for d in dec.feed(data, datagram=True))
    return out


def _both(cfg: SitlConfig, msgs, **gw):
    base = dict(origin=(cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_m), sysids=tuple(range(1, cfg.n_vehicles + 1)))
    base.update(gw)
    a = Gateway(GatewayConfig(kernels=True, **base))
    b = Gateway(GatewayConfig(kernels=False, **base))
    assert a._kern is not None and b._kern is None
    ca, cb = [], []
    for t, msg in msgs:
        ca.extend(a.handle(msg, t))
        cb.extend(b.handle(msg, t))
    return ca, cb, a, b


def _same(ca, cb):
    assert len(ca) == len(cb) and len(ca) >= 4
    for x, y in zip(ca, cb):
        assert (x.time_boot_ms, x.sysids, x.entities, x.tick) == (y.time_boot_ms, y.sysids, y.entities, y.tick)
        np.testing.assert_array_equal(x.mask, y.mask)
        np.testing.assert_array_equal(x.reports, y.reports)  # NaN in the same places
        for f in ("fused", "reference", "baseline"):
            u, v = getattr(x, f), getattr(y, f)
            assert (u is None) == (v is None), f
            if u is not None:
                np.testing.assert_array_equal(np.isnan(u), np.isnan(v), err_msg=f)
                np.testing.assert_allclose(u, v, rtol=0, atol=1e-6, equal_nan=True, err_msg=f)
        np.testing.assert_array_equal(x.flags, y.flags)
        np.testing.assert_array_equal(x.suspects, y.suspects)
        np.testing.assert_allclose(x.scores, y.scores, rtol=1e-5, atol=1e-5)
        assert (x.trusted, x.verdict, x.disputed) == (y.trusted, y.verdict, y.disputed)


def _cfg(n, liars, seed, bias=(5000.0, 0.0), n_lm=3):
    g = torch.Generator().manual_seed(seed)
    lms = tuple(tuple(float(v) for v in row) for row in
                torch.cat([(torch.rand(n_lm, 2, generator=g) * 2 - 1) * 10.0, torch.full((n_lm, 1), -2.5)], 1))
    return SitlConfig(n_vehicles=n, landmarks_ned_m=lms, byzantine=liars, seed=seed,
                      attack=AttackConfig(BiasAttack(*bias), malicious=tuple(s - 1 for s in liars)))


@pytest.mark.parametrize("defense", ["geomed_su", "geomed"])
@pytest.mark.parametrize("seed", [0, 1])
def test_kernel_cycle_equals_torch_cycle_with_liars_losses_and_nan(defense, seed):
    cfg = _cfg(9, (2, 5, 8), seed, bias=(8.0, 3.0))
    msgs = _wire(cfg, 10, seed, poison=0.05, drop=0.05)
    ca, cb, a, b = _both(cfg, msgs, defense=defense, defense_params={"beta": 1.0} if defense == "geomed_su" else {})
    _same(ca, cb)
    assert any(c.suspects.any() for c in ca)  # the scoring is exercised
    assert a.counters["claims"] == b.counters["claims"] > 0


def test_kernel_cycle_equals_torch_cycle_with_colluding_liars_and_a_liar_majority():
    # 4 of 9 colluding under one bias: a second cluster the verdict must weigh
    cfg = _cfg(9, (1, 3, 5, 7), 2, bias=(300.0, 0.0))
    ca, cb, _, _ = _both(cfg, _wire(cfg, 8, 2))
    _same(ca, cb)
    # 6 of 9 lie: no trustworthy majority (the untrusted path skips the scoring on both)
    cfg = _cfg(9, (1, 2, 3, 4, 5, 6), 3, bias=(300.0, 0.0))
    ca, cb, _, _ = _both(cfg, _wire(cfg, 8, 3))
    _same(ca, cb)
    assert not all(c.trusted for c in ca)


def test_kernel_cycle_equals_torch_cycle_at_32_vehicles_with_the_mean_baseline_off():
    cfg = _cfg(32, tuple(range(2, 15)), 4, n_lm=20)
    ca, cb, _, _ = _both(cfg, _wire(cfg, 6, 4, drop=0.02), baseline=None)
    _same(ca, cb)
    assert all(c.baseline is None for c in ca)


def test_other_defenses_on_the_kernel_path_use_its_median():
    cfg = _cfg(7, (2,), 5, bias=(50.0, 10.0))
    ca, cb, _, _ = _both(cfg, _wire(cfg, 6, 5), defense="krum")
    _same(ca, cb)


def test_claims_from_the_wire_payload_equal_claims_from_the_fields():
    """The gateway reads a decoded SWARM_PEER_REPORT's claims from its wire payload (one view per tick); a message
    without a decoded payload (built or packed here) is read from its fields: the same cycles, number for number,
    with NaN / absurd claims and lost messages; and an empty chunk (count 0: MAVLink 2 truncates the payload)."""
    import copy

    from bridge.gateway import _peer_fields

    cfg = _cfg(9, (2, 5), 6, bias=(8.0, 3.0))
    msgs = _wire(cfg, 8, 6, poison=0.05, drop=0.03)
    as_fields = []
    for t, msg in msgs:
        if msg.get_type() == "SWARM_PEER_REPORT":
            assert type(msg._payload) is bytearray
            msg = copy.copy(msg)
            msg._payload = bytes(msg._payload)  # not a decoded payload: the fields path
        as_fields.append((t, msg))
    base = dict(origin=(cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_m), sysids=tuple(range(1, 10)))
    a, b = Gateway(GatewayConfig(**base)), Gateway(GatewayConfig(**base))
    ca = [c for t, msg in msgs for c in a.handle(msg, t)]
    cb = [c for t, msg in as_fields for c in b.handle(msg, t)]
    assert len(ca) == len(cb) >= 6 and a.counters == b.counters and a.counters["claims_nan"] > 0
    for x, y in zip(ca, cb):
        np.testing.assert_array_equal(x.reports, y.reports)
        np.testing.assert_array_equal(x.fused, y.fused)
        np.testing.assert_array_equal(x.scores, y.scores)
    from bridge.gateway import _wire_payload

    plain = next(msg for _, msg in _wire(cfg, 2, 6) if msg.get_type() == "SWARM_PEER_REPORT")
    assert _wire_payload(plain, plain.count) is plain._payload  # decoded, unedited: the wire bytes
    plain.north_m = [1e4] * 16  # edited after decoding: its fields, not the stale payload
    assert _wire_payload(plain, plain.count) == (plain.count, plain.ids, plain.north_m, plain.east_m, plain.down_m)
    z = [0.0] * 16
    empty = m.MAVLink_swarm_peer_report_message(300, 1, 0, 1, 0, [0] * 16, z, z, z)
    dec = Decoder()
    (got,) = dec.feed(bytes(empty.pack(m.MAVLink(None, srcSystem=3, srcComponent=1))), datagram=True)
    assert len(got._payload) < 4 + 232  # truncated on the wire
    assert _peer_fields(got._payload) == (got.count, got.ids, got.north_m, got.east_m, got.down_m)


def test_a_gateway_warms_only_the_kernels_it_calls(monkeypatch):
    """Gateway start-up compiles (or loads) the layout kernels only -- the cold compile on a fresh checkout is theirs,
    not every kernel's; compile_kernels names what it warms, and refuses names it does not know."""
    monkeypatch.setattr(K, "_WARMED", set())
    assert not K.compiled(K.GATEWAY_KERNELS)
    Gateway(GatewayConfig(origin=(47.0, 8.0, 400.0), sysids=(1, 2, 3)))
    assert K._WARMED == set(K.GATEWAY_KERNELS) and K.compiled(K.GATEWAY_KERNELS) and not K.compiled()
    assert K.compile_kernels(K.GATEWAY_KERNELS) == 0.0  # already warm in this process
    with pytest.raises(ValueError, match="unknown kernel"):
        K.compile_kernels(("layout_fuse", "nope"))
    Gateway(GatewayConfig(origin=(47.0, 8.0, 400.0), sysids=(1, 2, 3), kernels=False))  # the torch cycle warms nothing
    assert K._WARMED == set(K.GATEWAY_KERNELS)


def test_kernel_cycle_equals_torch_cycle_when_the_consensus_contradicts_own_telemetry():
    # vehicle 4's own telemetry (GLOBAL_POSITION_INT and LOCAL_POSITION_NED) 40 m north of where its peers see it:
    # the consensus contradicts it and no reporter confirms it (disputed), the compiled telemetry test against numpy's
    cfg = _cfg(9, (2, 7), 5, bias=(8.0, 3.0))
    msgs = _wire(cfg, 8, 5, drop=0.03)
    for _, msg in msgs:
        if msg.get_srcSystem() == 4 and msg.get_type() == "GLOBAL_POSITION_INT":
            msg.lat += int(40.0 / 111319.49 * 1e7)
        elif msg.get_srcSystem() == 4 and msg.get_type() == "LOCAL_POSITION_NED":
            msg.x += 40.0
    ca, cb, _, _ = _both(cfg, msgs)
    _same(ca, cb)
    assert sum(4 in c.disputed for c in ca) >= len(ca) // 2, [c.disputed for c in ca]


def test_telemetry_check_kernel_matches_numpy_on_stale_missing_and_nan_rows():
    rng = np.random.default_rng(7)
    V, L, R = 6, 3, 5
    tab = np.full((256, 8), np.nan)
    tab[:, 3:6] = 0.0
    tab[:, 7] = -math.inf
    veh = np.array([3, 4, 7, 9, 11, 12], np.int64)
    for k, s in enumerate(veh):
        tab[s] = (*rng.normal(0, 5, 3), *rng.normal(0, 1, 3), 10.0 + 0.01 * k, 100.0 - (0.9 if k == 2 else 0.0))
    tab[veh[4], 0] = np.nan  # a NaN position
    clk = np.full(256, np.nan)
    clk[veh[:5]] = 0.5  # veh[5]: no clock yet
    ref = np.concatenate([tab[veh, 0:3] + rng.normal(0, 3, (V, 3)), rng.normal(0, 5, (L, 3))])
    claims = ref[None] + rng.normal(0, 3, (R, V + L, 3))
    valid = rng.random((R, V + L)) < 0.8
    claims[~valid] = np.nan
    tick_T, now, age, tol = 10.6, 100.05, 0.5, 2.0
    tel, contra, sup, nc = K.telemetry_check(tab, clk, veh, tick_T, now, age, ref, claims, valid, tol)
    t = tab[veh]
    dt = (tick_T - clk[veh]) - t[:, 6]
    want = t[:, 0:3] + t[:, 3:6] * dt[:, None]
    want[~((now - t[:, 7] <= age) & (np.abs(dt) <= age))] = np.nan
    np.testing.assert_allclose(tel, want, rtol=0, atol=1e-12, equal_nan=True)
    assert np.isnan(tel[[2, 5]]).all() and np.isnan(tel[4, 0]) and np.isfinite(tel[[0, 1, 3]]).all()  # stale, no clock, NaN
    with np.errstate(invalid="ignore"):
        want_c = ((ref[:V] - want) ** 2).sum(-1) > tol * tol
        want_s = valid[:, :V] & (((claims[:, :V] - want[None]) ** 2).sum(-1) <= tol * tol) & want_c[None]
    np.testing.assert_array_equal(contra, want_c)
    np.testing.assert_array_equal(sup, want_s)
    assert nc == int(want_c.sum()) > 0
