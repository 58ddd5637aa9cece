"""TUM and pose-CSV trajectories."""


import numpy as np
import pytest

from labkit.core import geometry as geo
from labkit.core.dataset import PoseTrack
from labkit.core.errors import LabError
from labkit.core.trajectory import read_pose_csv, read_tum, write_tum


def test_tum_and_pose_csv(tmp_path):
    rng = np.random.default_rng(2)
    T = geo.pose_to_transform(rng.normal(size=(4, 3)), geo.quat_normalize(rng.normal(size=(4, 4))))
    write_tum(tmp_path / "a.tum", PoseTrack(np.arange(4), np.arange(4) * 0.1, T,
                                            np.array([1, 1, 0, 1], bool)))
    t, T2 = read_tum(tmp_path / "a.tum")
    np.testing.assert_allclose(t, [0.0, 0.1, 0.3])
    np.testing.assert_allclose(T2, T[[0, 1, 3]], atol=1e-8)
    (tmp_path / "p.csv").write_text("t,x,y,z,qx,qy,qz,qw\n0,1000,0,0,0,0,0,1\n")
    _, T3 = read_pose_csv(tmp_path / "p.csv", units="mm")
    np.testing.assert_allclose(T3[0, :3, 3], [1, 0, 0])
    (tmp_path / "b.csv").write_text("t,x,y,z,qx,qy,qz,qw\n0,1,0,0,0,0,0,2\n")
    with pytest.raises(LabError, match="norm"):
        read_pose_csv(tmp_path / "b.csv")
