"""The transform tree: lookups through a common ancestor against hand-composed planar poses."""

import math

import numpy as np
import pytest

from torchmap.readers.tf import TransformTree


def test_transform_tree_inverse_chain_and_cycles():
    tree = TransformTree()
    tree.add("map", "odom", 0, (0, 0, math.sin(0.25), math.cos(0.25)), (1.0, 2.0, 0.0), static=True)
    tree.add("odom", "a", 0, (0, 0, 0, 1), (1.0, 0.0, 0.0), static=True)
    tree.add("odom", "b", 0, (0, 0, math.sin(0.5), math.cos(0.5)), (0.0, 1.0, 0.0), static=True)
    # a in b: siblings under odom, through their common parent.
    (q, p), ok = tree.lookup("b", "a", np.array([5]))
    # b = (0, 1, 1 rad) in odom; a = (1, 0, 0): a in b = R(-1) (a - b)
    d = np.array([1.0, -1.0])
    want = np.array([math.cos(1) * d[0] + math.sin(1) * d[1], -math.sin(1) * d[0] + math.cos(1) * d[1]])
    np.testing.assert_allclose(p[0, :2], want, rtol=0, atol=1e-12)
    assert ok.all() and tree.connected("map", "a") and not tree.connected("map", "nowhere")
    with pytest.raises(ValueError, match="two parents"):
        tree.add("map", "a", 0, (0, 0, 0, 1), (0, 0, 0), static=True)
    with pytest.raises(ValueError, match="no chain"):
        tree.lookup("map", "nowhere", np.array([0]))
