"""labkit.core.covariance: the clustered sandwich against closed forms."""

import numpy as np

from labkit.core.covariance import clustered_covariance


def test_independent_clusters_give_the_ordinary_least_squares_covariance():
    # y = a + noise, one residual per cluster: the sandwich is the robust (HC) variance of a
    # mean, sum(r^2) / N^2 with the N / (N - 1) correction.
    rng = np.random.default_rng(0)
    r = rng.normal(0, 0.3, 400)
    r -= r.mean()  # at the solution
    J = np.ones((400, 1))
    cov = clustered_covariance(J, r, np.arange(401))
    assert np.isclose(cov[0, 0], (r ** 2).sum() / 400 ** 2 * 400 / 399)


def test_a_prior_is_information_in_the_middle_of_the_sandwich():
    # Unknown b is seen only by its prior (sigma 0.2): its variance is the prior's, and a's
    # is the data's alone.
    rng = np.random.default_rng(1)
    r = rng.normal(0, 0.3, 100)
    r -= r.mean()
    J = np.zeros((101, 2))
    J[:100, 0] = 1.0
    J[100, 1] = 1 / 0.2
    fun = np.r_[r, 0.0]
    cov = clustered_covariance(J, fun, np.arange(101), prior_rows=1)
    assert np.isclose(cov[1, 1], 0.2 ** 2)
    assert np.isclose(cov[0, 0], (r ** 2).sum() / 100 ** 2 * 100 / 99)
    assert np.isclose(cov[0, 1], 0.0)
    # Without the prior's rows counted, b's variance would come out zero, not 0.04.
    assert clustered_covariance(J, fun, np.arange(101))[1, 1] == 0.0
