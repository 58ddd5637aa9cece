"""labkit score: T_body_cad's normalised error against its stated covariance, and the
band of spreads an honest sigma gives."""

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from labkit.core import geometry as geo
from labkit.core.dataset import PoseTrack
from labkit.mocap import uncertainty as unc
from labkit.mocap.uncertainty import AXES, SOURCES
from labkit.sim.score import body_cad_normalised_errors, honest_spread_band, normalised_error_spread


def _transform(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def test_body_cad_normalised_error_is_taken_in_the_cad_frame():
    # The estimate is turned far from the identity, and the stated sigma differs per axis,
    # so an error taken in the body frame (T_true T_est^-1) instead of the CAD frame would
    # be whitened by the wrong axes' sigma.
    T_est = _transform([0.4, -1.9, 0.7], [0.3, -0.1, 1.2])
    e_att, e_pos = np.array([2e-3, -1e-3, 5e-4]), np.array([1e-3, 0.0, -2e-3])
    T_true = T_est @ _transform(e_att, e_pos)
    sd_att, sd_pos = np.array([1e-3, 4e-3, 2e-3]), np.array([5e-4, 1e-3, 2e-3])
    cov = np.diag(np.r_[sd_att, sd_pos] ** 2)
    pos, att = body_cad_normalised_errors(T_est, T_true, cov)
    assert np.isclose(att, np.sqrt(np.mean((e_att / sd_att) ** 2)), rtol=1e-6)
    assert np.isclose(pos, np.sqrt(np.mean((e_pos / sd_pos) ** 2)), rtol=1e-6)
    # ...and the body frame's value would differ, so the check above tells the frames apart.
    body_frame = np.sqrt(np.mean((T_est[:3, :3] @ e_att / sd_att) ** 2))
    assert not np.isclose(body_frame, att, rtol=0.05)


def test_a_correlated_covariance_whitens_the_error_as_a_whole():
    # Attitude errors along the direction the covariance stretches cost little; across it, a lot.
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    cov = A @ A.T * 1e-6 + np.eye(6) * 1e-9
    w, V = np.linalg.eigh(cov[:3, :3])
    along, across = V[:, -1] * np.sqrt(w[-1]), V[:, 0] * np.sqrt(w[0])
    T = np.eye(4)
    for e, expected in ((along, 1 / np.sqrt(3)), (across, 1 / np.sqrt(3))):
        _, att = body_cad_normalised_errors(T, _transform(e, [0, 0, 0]), cov)
        assert np.isclose(att, expected, rtol=1e-3)


def _sigma_rows(n: int, per_source: dict[str, tuple[float, float]]) -> pd.DataFrame:
    """A poses_sigma.csv table of n frames whose sources (name -> (mm on each axis, deg))
    are the same on every frame; the others 0."""
    cols = {"frame": np.arange(n)}
    for s in SOURCES:
        mm, deg = per_source.get(s, (0.0, 0.0))
        cols |= {f"{s}_{a}_mm": np.full(n, mm) for a in AXES}
        cols[f"{s}_att_deg"] = np.full(n, deg)
    for a in AXES:
        cols[f"sigma_{a}_mm"] = np.sqrt(sum(cols[f"{s}_{a}_mm"] ** 2 for s in SOURCES))
    cols["sigma_att_deg"] = np.sqrt(sum(cols[f"{s}_att_deg"] ** 2 for s in SOURCES))
    return pd.DataFrame(cols)


def test_the_honest_spread_of_one_capture_wide_error_is_a_chi_draw():
    """One error for the whole capture (here T_body_cad's) makes a sequence's spread one
    draw of chi with 3 degrees of freedom over sqrt(3); errors new on every frame (Motive's
    noise) average out, to chi with 3N over sqrt(3N)."""
    n = 200
    lo, hi = np.sqrt(chi2(3).ppf([0.05, 0.95]) / 3)
    band = honest_spread_band(_sigma_rows(n, {"body_cad": (0.4, 0.03)}))
    np.testing.assert_allclose(band, [lo, hi, lo, hi], atol=0.04)
    lo, hi = np.sqrt(chi2(3 * n).ppf([0.05, 0.95]) / (3 * n))
    band = honest_spread_band(_sigma_rows(n, {"mocap": (0.8, 0.02)}))
    np.testing.assert_allclose(band, [lo, hi, lo, hi], atol=0.01)
    # Half of each frame's variance from each: between the two.
    band = honest_spread_band(_sigma_rows(n, {"body_cad": (0.4, 0.02), "mocap": (0.4, 0.02)}))
    assert 0.5 < band[0] < 0.8 and 1.2 < band[1] < 1.4


def test_an_honest_sigma_s_spread_falls_in_its_band_nine_times_in_ten():
    """A target turning a full turn 3 m from the camera, T_body_cad off by one draw of
    register's covariance on city seed 3 (its axes' sigma 0.025-0.036 deg, 0.35-0.55 mm,
    CAD frame) and every frame by Motive-like noise (camera frame): the errors made through
    the chain's geometry, the sigma table by labkit.mocap's propagation.  Over 400 such
    captures the spread lies in the band 90 times in 100: the band's shared draw per
    camera axis stands for an error that turns with the target (docs/ingest.md)."""
    n = 120
    turn = np.linspace(0, 2 * np.pi, n, endpoint=False)
    T_ct = np.stack([geo.make_transform(Rotation.from_rotvec([0, a, 0]).as_matrix(),
                                        [0.1, -0.05, 3.0]) for a in turn])
    cov_body_cad = np.diag(np.r_[np.radians([0.025, 0.027, 0.036]),
                                 [3.5e-4, 3.7e-4, 5.5e-4]] ** 2)
    cov_frame = np.diag(np.r_[np.radians([0.02] * 3), [6e-4] * 3] ** 2)
    zeros = np.zeros((n, 6, 6))
    etas = dict.fromkeys(SOURCES, zeros) | {
        "body_cad": unc.body_cad_eta(T_ct, cov_body_cad),
        "mocap": np.broadcast_to(cov_frame, (n, 6, 6)).copy()}
    sigma = unc.sigma_table(np.arange(n), T_ct, np.ones(n, bool), etas)
    band = honest_spread_band(sigma)
    true = PoseTrack(np.arange(n), turn, T_ct, np.ones(n, bool))
    rng = np.random.default_rng(1)
    inside = []
    for _ in range(400):
        xi = rng.multivariate_normal(np.zeros(6), cov_body_cad)
        eta = rng.multivariate_normal(np.zeros(6), cov_frame, n)
        T_est = np.stack([_transform(e[:3], e[3:]) for e in eta]) @ T_ct @ \
            _transform(xi[:3], xi[3:])
        pos, att = normalised_error_spread(PoseTrack(np.arange(n), turn, T_est,
                                                     np.ones(n, bool)), true, sigma)
        inside.append((band[0] <= pos <= band[1], band[2] <= att <= band[3]))
    assert np.all(np.abs(np.mean(inside, axis=0) - 0.9) < 0.05), np.mean(inside, axis=0)
