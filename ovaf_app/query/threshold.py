"""Choose which points answer a query: the paper's histogram-peak threshold, or a manual / top-k override.

Automatic threshold (paper sec. 3.3: "the last prominent peak in the histogram of s(p)"):
  1. histogram of the finite scores (`bins` bins over [min, max]), Gaussian-smoothed (`smooth_bins`);
  2. peaks of log(1 + smoothed counts) with prominence >= `prominence` (log units, so a small but distinct
     high-score bump -- a light switch is 30 of 380k kitchen points -- counts as much as a big one), each
     holding at least `min_peak_points` points from its valley up (an absolute count: a share of the cloud
     would reject the smallest parts); the reference's unfiltered `find_peaks` picks noise spikes instead;
  3. the last (highest-score) such peak is the answer's mode, unless selecting it would take more than
     `max_fraction` of the points (then it is the background's mode and there is no answer bump);
     `anchor="valley"` (default) thresholds at the histogram minimum between it and the adjacent lower
     peak (any peak of prominence >= `valley_prominence`; the minimum nearest the peak on ties), so the
     whole bump and nothing of its neighbour is selected; `anchor="peak"` uses the peak's centre as the
     reference code does (which keeps only the upper half of the bump). The adjacent peak, not the
     prominence base: when two parts' bumps are about as high (banana and apple for "the yellow fruit"),
     the base of the upper one lies below both and its minimum would take the neighbour in too.
Further instances (`sibling_threshold`): a lower threshold, `share` of the way from the background level
(the median score) up to the answer's threshold, below which no point is another instance of the answer.
Fallback (mode "fallback"), never an exception: when there is no such peak, the `fallback_quantile`
quantile of the finite scores, raised so that at most `fallback_points` points lie above it: nothing stands
out, and what is answered is about an object's size however large the scene (a floor of rooms). Constant or
all-NaN scores select nothing. NaN scores are never selected.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .. import native


@dataclass
class ThresholdConfig:
    bins: int = 128
    smooth_bins: float = 1.5          # Gaussian sigma, in bins
    prominence: float = 0.5           # in log(1 + count) units
    min_peak_points: int = 20
    min_peak_fraction: float = 0.0    # ... and at least this share of the finite points (0: parts are tiny)
    max_fraction: float = 0.4         # a "peak" that selects more than this is the background
    fallback_quantile: float = 0.99
    fallback_points: int = 4000       # ... and at most this many points above the fallback (0: no cap)
    anchor: str = "valley"            # "valley" or "peak"
    valley_prominence: float = 0.3    # peaks that bound a valley (lower than `prominence`: any real bump)
    range_quantile: float = 0.0       # histogram over [this quantile, max] (0 = [min, max])


@dataclass
class Selection:
    threshold: float
    indices: np.ndarray               # (K,) int64, selected point indices (ascending)
    mode: str                         # "auto", "fallback", "manual", "top-k"


def _gauss_kernel(sigma: float) -> np.ndarray:
    r = max(1, int(np.ceil(3 * sigma)))
    x = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / max(sigma, 1e-6)) ** 2)
    return k / k.sum()


def histogram(scores: np.ndarray, bins: int = 128, range_quantile: float = 0.0,
              use_native: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(counts, bin edges) of the finite scores over their range.

    The compiled kernel (native/csrc/scores.cpp) when available; this bincount (faster than np.histogram) is
    its reference and the path without it. With range_quantile > 0 the bins span [that quantile, max] and
    lower scores are left out (numpy only)."""
    s = np.asarray(scores, np.float32)
    kern = native.kernels() if use_native and range_quantile <= 0 and s.ndim == 1 else None
    if kern is not None:
        counts, lo_hi = kern.score_histogram(torch.from_numpy(np.require(s, requirements="CW")), int(bins))
        lo, hi = (float(v) for v in lo_hi)                # lo > hi: no finite score
    else:
        lo, hi = float(s.min(initial=np.inf)), float(s.max(initial=-np.inf))
        if not (np.isfinite(lo) and np.isfinite(hi)):  # NaN / inf present (min/max propagate NaN): drop them
            s = s[np.isfinite(s)]
            lo, hi = float(s.min(initial=np.inf)), float(s.max(initial=-np.inf))
        if s.size and range_quantile > 0:
            lo = float(np.quantile(s, range_quantile))
            s = s[s >= lo]
    if not lo <= hi:
        return np.zeros(bins, np.int64), np.linspace(0.0, 1.0, bins + 1)
    if hi <= lo:
        hi = lo + 1e-6
    if kern is None:
        idx = ((s - np.float32(lo)) * np.float32(bins / (hi - lo))).astype(np.int32)
        np.minimum(idx, bins - 1, out=idx)
        counts = np.bincount(idx, minlength=bins)
    else:
        counts = counts.numpy()
    return counts, np.linspace(lo, hi, bins + 1)


def auto_threshold(scores: np.ndarray, cfg: ThresholdConfig | None = None) -> tuple[float, str]:
    """The threshold value and its mode ("auto" or "fallback") for one score vector."""

    cfg = cfg or ThresholdConfig()
    counts, edges = histogram(scores, cfg.bins, cfg.range_quantile)
    n = int(np.isfinite(scores).sum()) if cfg.range_quantile > 0 else int(counts.sum())
    if n == 0:
        return 1.0, "fallback"
    if edges[-1] - edges[0] < 1e-5:
        return float(edges[0]), "fallback"  # constant: nothing stands out, nothing is selected (strict >)
    centres = 0.5 * (edges[:-1] + edges[1:])
    smooth = np.convolve(counts.astype(np.float64), _gauss_kernel(cfg.smooth_bins), mode="same")
    # Pad so a bump in the last bin is a peak, and the first bin can be one too.
    h = np.log1p(np.concatenate([[0.0], smooth, [0.0]]))
    peaks, bases = prominent_peaks(h, cfg.prominence)
    peaks = peaks - 1
    bases = np.clip(bases - 1, 0, cfg.bins - 1)
    bounds = np.sort(prominent_peaks(h, min(cfg.valley_prominence, cfg.prominence))[0] - 1)
    tail = np.cumsum(counts[::-1])[::-1]          # tail[i] = points in bins >= i
    min_pts = max(cfg.min_peak_points, cfg.min_peak_fraction * n)
    for p, b in sorted(zip(peaks.tolist(), bases.tolist()), reverse=True):
        if cfg.anchor == "peak":
            thr, start = float(centres[p]), p
        else:
            k = int(np.searchsorted(bounds, p))            # bounds[k - 1]: the adjacent lower peak
            lo = max(b, int(bounds[k - 1])) if k > 0 else b
            seg = smooth[lo:p + 1]
            valley = lo + len(seg) - 1 - int(np.argmin(seg[::-1]))
            thr, start = float(edges[valley]), valley
        mass = tail[start] if start < cfg.bins else 0
        if mass < min_pts:
            continue  # a handful of outliers, not a region
        if mass > cfg.max_fraction * n:
            break  # reached the background's mode: no answer bump above it
        return thr, "auto"
    return _quantile(scores, fallback_quantile(cfg, n)), "fallback"


def fallback_quantile(cfg: ThresholdConfig, n: int) -> float:
    """The quantile a fallback thresholds `n` finite scores at: `fallback_quantile`, or higher where more than
    `fallback_points` points would lie above it."""
    q = float(cfg.fallback_quantile)
    if cfg.fallback_points > 0 and n > 1:
        q = max(q, 1.0 - cfg.fallback_points / n)
    return q


def prominent_peaks(x: np.ndarray, min_prominence: float) -> tuple[np.ndarray, np.ndarray]:
    """(peak indices, their left bases) of the local maxima of `x` with prominence >= `min_prominence`: the
    peaks and `left_bases` of scipy.signal.find_peaks(x, prominence=min_prominence), which the tests compare
    against (a plateau's peak is its middle). Written out for the ~130-bin histogram because importing
    scipy.signal costs ~0.6 s of every command's start-up."""
    v = np.asarray(x, np.float64).tolist()
    n = len(v)
    peaks, bases = [], []
    i = 1
    while i < n - 1:
        if v[i - 1] < v[i]:
            ahead = i + 1
            while ahead < n - 1 and v[ahead] == v[i]:
                ahead += 1
            if v[ahead] < v[i]:
                peak = (i + ahead - 1) // 2
                # Prominence: walk each way until a higher sample, keeping the lowest value passed.
                top, left_min, left_base, j = v[peak], v[peak], peak, peak
                while j >= 0 and v[j] <= top:
                    if v[j] < left_min:
                        left_min, left_base = v[j], j
                    j -= 1
                right_min, j = top, peak
                while j < n and v[j] <= top:
                    right_min = min(right_min, v[j])
                    j += 1
                if top - max(left_min, right_min) >= min_prominence:
                    peaks.append(peak)
                    bases.append(left_base)
                i = ahead
        i += 1
    return np.asarray(peaks, np.int64), np.asarray(bases, np.int64)


QUANTILE_NARROW_MIN = 1 << 20  # score vectors this long find their quantile among a histogram bin's scores


def _quantile(scores: np.ndarray, q: float) -> float:
    """np.quantile (linear interpolation) of the finite scores, exactly. Long vectors: the two order statistics
    it interpolates lie in a few bins of a histogram, so only the scores of those bins are partitioned (a
    partition of all of them dominated a fallback query on a large scene); short ones partition everything."""
    s = np.asarray(scores, np.float32)
    if not np.isfinite(s.min(initial=0.0)) or not np.isfinite(s.max(initial=0.0)):
        s = s[np.isfinite(s)]
    if s.size < QUANTILE_NARROW_MIN:
        return float(np.quantile(s, q)) if s.size else 1.0
    counts, edges = histogram(s, 1024)
    n = int(counts.sum())
    rank = float(q) * (n - 1)
    lo_rank, hi_rank = int(np.floor(rank)), min(int(np.floor(rank)) + 1, n - 1)
    cum = np.cumsum(counts)
    b0 = int(np.searchsorted(cum, lo_rank, side="right"))
    b1 = int(np.searchsorted(cum, hi_rank, side="right"))
    lo_v, hi_v = edges[max(b0 - 1, 0)], edges[min(b1 + 2, len(edges) - 1)]  # a bin of margin each way
    keep = s >= lo_v if b0 > 0 else None  # a window reaching an end of the range needs no comparison there
    below = s.size - int(np.count_nonzero(keep)) if keep is not None else 0  # s is finite: the rest lie below
    if b1 + 2 < len(counts):
        keep = s <= hi_v if keep is None else keep & (s <= hi_v)
    inside = s if keep is None else s[keep]
    if not below <= lo_rank or below + inside.size <= hi_rank:  # rounding put a statistic outside: be plain
        return float(np.quantile(s, q))
    a, b = np.partition(inside, (lo_rank - below, hi_rank - below))[[lo_rank - below, hi_rank - below]]
    # np.quantile's own interpolation between the two order statistics, at the same fraction of the way.
    return float(np.quantile(np.array([a, b], np.float32), rank - lo_rank))


BACKGROUND_SAMPLE = 4096  # the background level is the median of this many spread scores (about)


def sibling_threshold(scores: np.ndarray, threshold: float, share: float) -> float:
    """background + share * (threshold - background), background = the median of a spread sample of the
    finite scores (BACKGROUND_SAMPLE of them, about); `threshold` itself when there are none or the
    background is not below it."""
    s = np.asarray(scores, np.float32)
    sample = s[::max(1, s.size // BACKGROUND_SAMPLE)]
    sample = sample[np.isfinite(sample)]
    if sample.size == 0:
        return float(threshold)
    background = float(np.median(sample))
    if not background < threshold:
        return float(threshold)
    return background + float(share) * (float(threshold) - background)


def select(scores: np.ndarray, threshold: float | None = None, top_k: int | None = None,
           cfg: ThresholdConfig | None = None) -> Selection:
    """Selected point indices: top-k if given, else scores > manual threshold, else the automatic threshold."""
    s = np.asarray(scores, np.float32)
    if top_k is not None:
        k = int(min(max(top_k, 0), s.size))
        if k == 0:
            return Selection(float(np.nanmax(s)) if s.size and np.isfinite(s).any() else 1.0, np.zeros(0, np.int64), "top-k")
        clean = np.where(np.isfinite(s), s, -np.inf)
        idx = np.argpartition(-clean, k - 1)[:k]
        idx = idx[np.isfinite(clean[idx])]
        thr = float(clean[idx].min()) if idx.size else 1.0
        return Selection(thr, np.sort(idx).astype(np.int64), "top-k")
    if threshold is not None:
        thr, mode = float(threshold), "manual"
    else:
        thr, mode = auto_threshold(s, cfg)
    return Selection(thr, np.flatnonzero(s > thr).astype(np.int64), mode)
