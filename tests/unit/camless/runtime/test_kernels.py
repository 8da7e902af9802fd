"""camless.runtime.kernels: borrowed views are the same arrays, and their owners are not released early."""

from __future__ import annotations

import numpy as np
from numba import njit

from camless.runtime.kernels import borrow, keep


@njit
def _fill_through_views(a, b):
    va, vb = borrow(a), borrow(b)
    for i in range(va.shape[0]):
        for j in range(va.shape[1]):
            va[i, j] = 10.0 * i + j
    row = va[1]  # a view of a borrowed view: borrowed too
    for j in range(vb.shape[0]):
        vb[j] = row[j % row.shape[0]]
    return va.shape[0], va.shape[1], va.strides[0], vb.strides[0]


@njit
def _scratch_kept(n):
    own = np.empty(n)
    w = borrow(own)
    for i in range(n):
        w[i] = i
    # allocations while the view is live would reuse own's memory if numba had released it after its last use
    junk = 0.0
    for _ in range(50):
        tmp = np.full(n, -1.0)
        junk += tmp[0]
    s = 0.0
    for i in range(n):
        s += w[i]
    keep(own)
    return s, junk


def test_a_borrowed_view_reads_and_writes_the_array_itself() -> None:
    a, b = np.zeros((3, 4)), np.zeros(7)
    shape0, shape1, stride_a, stride_b = _fill_through_views(a, b)
    assert (shape0, shape1, stride_a, stride_b) == (3, 4, a.strides[0], b.strides[0])
    assert np.array_equal(a, 10.0 * np.arange(3)[:, None] + np.arange(4)[None, :])
    assert np.array_equal(b, a[1][np.arange(7) % 4])


def test_a_non_contiguous_array_keeps_its_strides() -> None:
    base = np.zeros((6, 8))
    a = base[::2, 1::3]  # not contiguous
    _fill_through_views(a, np.zeros(2))
    assert np.array_equal(base[::2, 1::3], 10.0 * np.arange(3)[:, None] + np.arange(3)[None, :])
    assert base[1].sum() == 0.0 and base[:, 0].sum() == 0.0  # nothing written between the strided elements


def test_kept_scratch_outlives_its_borrowed_view() -> None:
    s, junk = _scratch_kept(1000)
    assert s == sum(range(1000)) and junk == -50.0


def test_borrowing_leaves_the_owner_reference_count_alone() -> None:
    import sys

    a, b = np.zeros((3, 4)), np.zeros(5)
    before = sys.getrefcount(a), sys.getrefcount(b)
    for _ in range(100):
        _fill_through_views(a, b)
    assert (sys.getrefcount(a), sys.getrefcount(b)) == before
