"""The covariances the marginals tests compare relloc's against: the inverse of a graph's whole
information matrix, by a dense QR of its Jacobian (good to about cond * eps, where a Cholesky
elimination is good to cond^2 * eps)."""

import gtsam
import numpy as np


def dense_joint(graph, values):
    """A function of keys giving their joint covariance, from the dense inverse at `values`."""
    ordering = gtsam.Ordering()
    for key in values.keys():
        ordering.push_back(key)
    jacobian, _ = graph.linearize(values).jacobian(ordering)
    r_inv = np.linalg.inv(np.linalg.qr(jacobian, mode="r"))
    dense = r_inv @ r_inv.T
    where = {key: 3 * i for i, key in enumerate(values.keys())}

    def joint(keys) -> np.ndarray:
        index = np.concatenate([np.arange(3) + where[key] for key in keys])
        return dense[np.ix_(index, index)]

    return joint
