"""Disk packings (issue 5 groundwork): contact counts of the paper's lattice, hexagonal
coordination, jitter without overlap, seeded strength scatter."""

import numpy as np
import pytest

from fem_contact.model.packing import (
    Packing,
    hex_lattice,
    jitter,
    square_lattice,
    strength_scatter,
)


def test_paper_specimen_has_49_contacts_per_column_and_24_per_row():
    p = square_lattice(25, 50, 5e-4)
    assert p.n == 1250
    assert p.bbox() == pytest.approx((0.0, 25e-3, 0.0, 50e-3))
    pairs = p.contacts()
    col, row = pairs % 25, pairs // 25
    vertical = col[:, 0] == col[:, 1]
    horizontal = row[:, 0] == row[:, 1]
    assert np.all(vertical ^ horizontal)  # no diagonal pairs
    assert vertical.sum() == 49 * 25 and horizontal.sum() == 24 * 50
    assert np.abs(p.gaps(pairs)).max() < 1e-15


def test_hexagonal_packing_inner_disks_touch_six():
    p = hex_lattice(8, 7, 1.0)
    pairs = p.contacts()
    deg = np.bincount(pairs.ravel(), minlength=p.n)
    x, y = p.centres.T
    inner = (x > 2.5) & (x < x.max() - 2.5) & (y > 2.5) & (y < y.max() - 2.5)
    assert inner.sum() > 10 and np.all(deg[inner] == 6)
    assert deg.max() == 6


def test_gap_tolerance_selects_the_closed_pairs():
    p = Packing(np.array([[0.0, 0.0], [2.0 + 1e-6, 0.0], [4.5, 0.0]]), np.ones(3))
    assert p.contacts().tolist() == []
    assert p.contacts(tol=2e-6).tolist() == [[0, 1]]
    assert p.contacts(tol=0.6).tolist() == [[0, 1], [1, 2]]


def test_jitter_is_seeded_and_never_overlaps():
    p = square_lattice(10, 20, 1.0)
    a, b = jitter(p, 0.05, seed=3), jitter(p, 0.05, seed=3)
    assert np.array_equal(a.centres, b.centres)
    assert not np.array_equal(a.centres, jitter(p, 0.05, seed=4).centres)
    assert np.linalg.norm(a.centres - p.centres, axis=1).max() <= 0.05
    tree_pairs = a.contacts(tol=1.0)  # every near pair
    assert a.gaps(tree_pairs).min() >= 0.0
    # the lattice's contacts open by at most four times the amplitude: bondable with that
    assert len(a.contacts(tol=0.2)) == len(p.contacts())
    assert len(a.contacts(tol=0.0)) < len(p.contacts())


def test_strength_scatter_mean_one_and_cov():
    f = strength_scatter(200_000, 0.2, seed=1)
    assert np.all(f > 0)
    assert f.mean() == pytest.approx(1.0, abs=0.005)
    assert f.std() / f.mean() == pytest.approx(0.2, rel=0.02)
    assert np.array_equal(f[:10], strength_scatter(200_000, 0.2, seed=1)[:10])
    assert np.all(strength_scatter(5, 0.0, seed=0) == 1.0)


def test_bad_arguments():
    with pytest.raises(ValueError):
        Packing(np.zeros((2, 3)), np.ones(2))
    with pytest.raises(ValueError):
        Packing(np.zeros((2, 2)), np.array([1.0, -1.0]))
    with pytest.raises(ValueError):
        jitter(square_lattice(2, 2, 1.0), 1.0, seed=0)
