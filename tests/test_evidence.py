"""Tests of torchmap.model.evidence.Evidence: validation of every documented bad input, a bit-exact
save / load round trip, step slicing and stacking, and the seen / observed views."""

import json

import numpy as np
import pytest
import torch

from torchmap.model.evidence import EVIDENCE_FORMAT, Evidence
from torchmap.model.grid import Grid

torch.set_num_threads(1)

GRID = Grid(origin=(0.1 + 0.2, -1.0 / 3.0), resolution=0.05, shape=(3, 4))


def _arrays(seed, T=5, shape=(3, 4)):
    g = torch.Generator().manual_seed(seed)
    hits = torch.poisson(torch.full((T, *shape), 0.7), generator=g)
    passes = torch.poisson(torch.full((T, *shape), 1.5), generator=g) + 0.25 * torch.rand(T, *shape, generator=g)
    L = hits * 6.21 - passes * 4.82
    return L, hits, passes


# --------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------
def test_valid_evidence_and_its_views():
    L, h, m = _arrays(1)
    ev = Evidence(GRID, L, h, m, {"source": "test"})
    assert ev.T == 5 and ev.has_counts and ev.hits.dtype == torch.float64
    assert torch.equal(ev.seen, (h + m > 0) | (L != 0))
    assert torch.equal(ev.observed, ev.seen.any(0))
    only_lo = Evidence(GRID, L)
    assert not only_lo.has_counts and only_lo.hits is None and only_lo.passes is None
    assert torch.equal(only_lo.seen, L != 0)
    # integer arrays are accepted and become float64 counts
    ev_int = Evidence(GRID, L, h.to(torch.int64), m.round().to(torch.int32))
    assert ev_int.hits.dtype == torch.float64 and ev_int.passes.dtype == torch.float64
    # a cell seen only through its counts (log-odds exactly 0) is seen
    h2, m2, L2 = torch.zeros(2, 3, 4), torch.zeros(2, 3, 4), torch.zeros(2, 3, 4)
    m2[1, 2, 3] = 0.5
    assert Evidence(GRID, L2, h2, m2).observed.nonzero().tolist() == [[2, 3]]


@pytest.mark.parametrize("which", ["hits", "passes"])
def test_refuses_negative_counts(which):
    L, h, m = _arrays(2)
    bad = {"hits": h.clone(), "passes": m.clone()}
    bad[which][3, 1, 2] = -1e-12
    with pytest.raises(ValueError, match=rf"{which} must be counts >= 0 \(found 1 negative"):
        Evidence(GRID, L, bad["hits"], bad["passes"])


@pytest.mark.parametrize("which", ["log_odds", "hits", "passes"])
@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_refuses_nan_and_inf(which, value):
    L, h, m = _arrays(3)
    arrs = {"log_odds": L.clone(), "hits": h.clone(), "passes": m.clone()}
    arrs[which][0, 0, 0] = value
    with pytest.raises(ValueError, match=rf"{which} must be finite"):
        Evidence(GRID, arrs["log_odds"], arrs["hits"], arrs["passes"])


def test_refuses_mismatched_shapes_and_wrong_grid():
    L, h, m = _arrays(4)
    with pytest.raises(ValueError, match=r"hits must have the shape of log_odds \(5, 3, 4\)"):
        Evidence(GRID, L, h[:4], m[:4])
    with pytest.raises(ValueError, match=r"passes must have the shape of log_odds"):
        Evidence(GRID, L, h, m[:3])
    with pytest.raises(ValueError, match=r"log_odds must have shape \(T, 3, 4\), got \(5, 4, 3\)"):
        Evidence(GRID, L.transpose(1, 2))
    with pytest.raises(ValueError, match=r"hits must have shape \(T, 3, 4\)"):
        Evidence(GRID, L, h[:, :, :3], m[:, :, :3])
    with pytest.raises(ValueError, match=r"log_odds must have shape"):
        Evidence(GRID, L[0])  # (H, W), not (T, H, W)
    with pytest.raises(ValueError, match="grid must be a torchmap.model.grid.Grid"):
        Evidence({"shape": (3, 4)}, L)
    with pytest.raises(ValueError, match=r"log_odds must have shape \(T, 4, 4\)"):
        Evidence(Grid(origin=(0.0, 0.0), resolution=1.0, shape=(4, 4)), L)
    with pytest.raises(ValueError, match="at least one step"):
        Evidence(GRID, torch.zeros(0, 3, 4))
    with pytest.raises(ValueError, match="real tensor"):
        Evidence(GRID, L != 0)  # bool
    with pytest.raises(ValueError, match="meta must be a dict"):
        Evidence(GRID, L, meta=["not", "a", "dict"])


def test_refuses_only_one_of_hits_and_passes():
    L, h, m = _arrays(5)
    with pytest.raises(ValueError, match="hits and passes must be given together"):
        Evidence(GRID, L, h, None)
    with pytest.raises(ValueError, match="hits and passes must be given together"):
        Evidence(GRID, L, None, m)
    with pytest.raises(ValueError, match="hits and passes must be given together"):
        Evidence.stack(GRID, list(L), hits=list(h))


# --------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------
def _bits(t):
    return t.contiguous().view(torch.int64)


@pytest.mark.parametrize("with_counts", [True, False])
def test_save_load_round_trip_is_bit_exact(tmp_path, with_counts):
    seed = 6
    L, h, m = _arrays(seed)
    L = L + 1e-3 * torch.randn(L.shape, generator=torch.Generator().manual_seed(seed))
    L[0, 0, 0] = -0.0  # sign of zero and a subnormal survive
    L[0, 0, 1] = 5e-324
    m[1, 1, 1] = 1.0 / 3.0
    meta = {"source": "sim", "hit_rule": "entry", "step": "loop", "nested": {"a": [1, 2.5, None]}}
    ev = Evidence(GRID, L, h if with_counts else None, m if with_counts else None, meta)
    path = tmp_path / "ev.npz"
    ev.save(path)
    back = Evidence.load(path)
    assert back.grid == ev.grid and back.grid.origin == (0.1 + 0.2, -1.0 / 3.0)
    assert back.meta == meta and back.has_counts == with_counts
    assert torch.equal(_bits(back.log_odds), _bits(ev.log_odds)), f"seed {seed}"
    if with_counts:
        assert torch.equal(_bits(back.hits), _bits(ev.hits)) and torch.equal(_bits(back.passes), _bits(ev.passes))
    # the file holds no pickles and says its format
    with np.load(path, allow_pickle=False) as z:
        assert int(z["evidence_format"]) == EVIDENCE_FORMAT
        assert json.loads(str(z["meta"])) == meta
        assert ("hits" in z) == with_counts


def test_arrays_with_prefix_and_format_check():
    L, h, m = _arrays(7)
    ev = Evidence(GRID, L, h, m, {"k": 1})
    arrs = ev.arrays(prefix="ev_")
    assert set(arrs) == {"ev_log_odds", "ev_hits", "ev_passes", "ev_grid", "ev_meta", "ev_evidence_format"}
    back = Evidence.from_arrays(arrs, prefix="ev_")
    assert torch.equal(back.hits, ev.hits) and back.meta == {"k": 1}
    arrs["ev_evidence_format"] = np.int64(EVIDENCE_FORMAT + 1)
    with pytest.raises(ValueError, match="evidence format"):
        Evidence.from_arrays(arrs, prefix="ev_")


# --------------------------------------------------------------------------------------
# Steps
# --------------------------------------------------------------------------------------
def test_steps_slicing_and_stack():
    L, h, m = _arrays(8, T=6)
    ev = Evidence(GRID, L, h, m, {"source": "x"})
    part = ev.steps(slice(1, 4))
    assert part.T == 3 and part.grid == GRID and part.meta == {"source": "x"}
    assert torch.equal(part.log_odds, L[1:4]) and torch.equal(part.hits, h[1:4]) and torch.equal(part.passes, m[1:4])
    picked = ev.steps([5, 0, 2])
    assert torch.equal(picked.hits, h[[5, 0, 2]]) and torch.equal(picked.log_odds, L[[5, 0, 2]])
    mask = torch.tensor([True, False, True, False, False, True])
    assert torch.equal(ev.steps(mask).passes, m[mask])
    part.meta["source"] = "changed"  # a copy of meta, not the same dict
    assert ev.meta == {"source": "x"}
    lo_only = Evidence(GRID, L).steps(slice(0, 2))
    assert lo_only.hits is None and lo_only.T == 2
    with pytest.raises(ValueError, match="at least one step"):
        ev.steps(slice(3, 3))
    # stack: per-step lists of (H, W) grids
    st = Evidence.stack(GRID, list(L), list(h), list(m), meta={"a": 1})
    assert torch.equal(st.log_odds, L) and torch.equal(st.hits, h) and torch.equal(st.passes, m) and st.meta == {"a": 1}
    assert Evidence.stack(GRID, list(L)).hits is None
    with pytest.raises(ValueError, match="at least one step"):
        Evidence.stack(GRID, [])
