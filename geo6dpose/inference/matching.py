"""Mutual nearest neighbours between scene and template patch descriptors (paper Sec. 3.4).

For template ``i`` with descriptors ``p_i^q`` and scene descriptors ``p_s^j`` (cosine similarity
``S_i(j, q) = <p_s^j, p_i^q>`` of L2-normalised vectors), scene patch ``j`` matches template patch
``q*(j) = argmax_q S_i(j, q)``; the match is *mutual* iff ``argmax_j S_i(j, q*(j)) == j``.
``C_i`` counts the mutual matches, ``s_i`` is their mean similarity and
``score_i = gamma C_i / N_s + (1 - gamma) s_i``.

All templates of one object are matched in one call. The ``Ns x sum(N_i)`` similarity matrix is
never materialised: the valid template rows are packed once per database (sorted by patch count,
no padding) and processed in contiguous chunks whose similarity block stays in cache. The packed
copy may be stored in a narrower dtype than the matmul's (the database's float16): each chunk is
then upcast into one reused buffer right before its matmul, which gives the same similarities as
a float32 copy of the float16 values at half the memory. On CPU one
numba pass over the block produces the row-argmax (scene -> template), the column-argmax
(template -> scene) and the mutual flags; elsewhere (CUDA) torch reductions do the same. Ties go
to the lowest index on both sides, exactly like ``numpy.argmax``. Cost: the matmul
``2 Ns sum(N_i) D`` FLOPs plus one read of each block.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numba as nb
import numpy as np
import torch

from geo6dpose.errors import ConfigError

# Similarity-block budget per chunk (bytes). Measured on the 2-core AVX-512 machine: 8 MB
# (2 x L2) beats 4 and 16 MB; smaller blocks pay per-chunk overhead, larger ones spill. On CUDA
# the block only bounds memory.
_BLOCK_BYTES = {"cpu": 8 << 20, "cuda": 512 << 20}
_LAYOUT_CACHE_SIZE = 16


@dataclass
class MatchResult:
    """Mutual-nearest-neighbour matches of one scene against ``V`` templates.

    Attributes:
        count: (V,) int64, C_i = number of mutual matches.
        mean_sim: (V,) float32, s_i = mean cosine similarity of the mutual matches (0 if none).
        scene_to_template: (V x Ns) int64, index (into the template's ``Nmax`` rows) of the valid
            template patch nearest to each scene patch; -1 for a template without valid patches.
        mutual: (V x Ns) bool, the match of scene patch j is mutual.
        similarity: (V x Ns) float32, cosine similarity of that nearest patch (-inf if none).
    """

    count: torch.Tensor
    mean_sim: torch.Tensor
    scene_to_template: torch.Tensor
    mutual: torch.Tensor
    similarity: torch.Tensor


def l2_normalize(x: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Rows of ``x (...xD)`` scaled to unit length; zero rows stay zero."""
    return x / x.norm(dim=-1, keepdim=True).clamp_min(eps)


@dataclass(frozen=True)
class TemplateLayout:
    """The valid template rows of one object, packed for matching (built once per database).

    Templates are sorted by decreasing patch count (stable) and their valid rows concatenated
    without padding, so every similarity block is one contiguous slice and costs exactly
    ``2 Ns sum(N_i) D`` FLOPs.

    Attributes:
        desc: (sum N_i x D) packed descriptors, in the matmul dtype or a narrower storage dtype
            (upcast chunk by chunk, see the module docstring).
        order: (V',) int64 numpy, original index of each packed template (those with N_i > 0).
        offsets: (V'+1,) int64 numpy, packed template k owns rows offsets[k]:offsets[k+1].
        rows: (V x Nmax) int64, padded row of each packed position (None when every template's
            valid rows are a prefix, the layout of :meth:`TemplateDatabase.padded`).
        counts: (V,) int64 numpy, N_i.
    """

    desc: torch.Tensor
    order: np.ndarray
    offsets: np.ndarray
    rows: torch.Tensor | None
    counts: np.ndarray


def pack_templates(template_desc: torch.Tensor, template_valid: torch.Tensor, dtype: torch.dtype,
                   normalize: bool) -> TemplateLayout:
    """:class:`TemplateLayout` of ``template_desc (V x Nmax x D)`` / ``template_valid (V x Nmax)``."""
    dev = template_desc.device
    valid = template_valid.to(device=dev, dtype=torch.bool)
    counts_t = valid.sum(1)
    counts = counts_t.cpu().numpy().astype(np.int64)
    nmax = valid.shape[1]
    order = np.argsort(-counts, kind="stable")
    order = order[counts[order] > 0]
    prefix = bool((valid == (torch.arange(nmax, device=dev)[None] < counts_t[:, None])).all())
    # A stable sort moves each template's valid rows to the front in their original order, so
    # lowest-index ties survive; `rows` maps the packed position back to the padded row.
    rows = None if prefix else torch.argsort((~valid).to(torch.uint8), dim=1, stable=True)
    order_t = torch.from_numpy(order).to(dev)
    sel = valid.index_select(0, order_t)
    if rows is None:
        packed = template_desc.index_select(0, order_t)[sel]
    else:
        packed = template_desc.index_select(0, order_t).gather(
            1, rows.index_select(0, order_t)[..., None].expand(-1, -1, template_desc.shape[2]))
        packed = packed[torch.arange(nmax, device=dev)[None] < counts_t[order_t][:, None]]
    packed = l2_normalize(packed.float()) if normalize else packed
    offsets = np.concatenate([[0], np.cumsum(counts[order])]).astype(np.int64)
    return TemplateLayout(packed.to(dtype).contiguous(), order, offsets, rows, counts)


def pack_flat(descriptors, offsets, dtype: torch.dtype, device: str | torch.device = "cpu") -> TemplateLayout:
    """:class:`TemplateLayout` straight from a database's flat storage (no padded copy).

    Args:
        descriptors: (P x D) rows of all templates, template i owning ``offsets[i]:offsets[i+1]``
            (numpy or torch; :class:`TemplateDatabase` order). Stored as given in ``dtype``
            (e.g. float16 storage for float32 matching), not renormalised.
        offsets: (V + 1,) int.

    The packed positions of a template are its rows in order, so ``scene_to_template`` indexes
    ``TemplateDatabase.template(i)`` rows directly (``rows`` is None).
    """
    offsets = np.asarray(offsets, np.int64)
    counts = np.diff(offsets)
    order = np.argsort(-counts, kind="stable")
    order = order[counts[order] > 0]
    idx = np.concatenate([np.arange(offsets[i], offsets[i + 1]) for i in order]) if len(order) else \
        np.zeros(0, np.int64)
    if isinstance(descriptors, torch.Tensor):
        packed = descriptors[torch.from_numpy(idx).to(descriptors.device)]
    else:  # index in numpy: a memory-mapped database is read once, in packed order
        packed = torch.from_numpy(np.ascontiguousarray(np.asarray(descriptors)[idx]))
    packed = packed.to(device=device, dtype=dtype).contiguous()
    return TemplateLayout(packed, order, np.concatenate([[0], np.cumsum(counts[order])]).astype(np.int64), None,
                          counts)


_layouts: dict[int, tuple] = {}


def _cached_layout(template_desc, template_valid, dtype, normalize) -> TemplateLayout:
    """Packing copies the whole database: do it once per (database tensor, dtype, normalize).

    Keyed by tensor identity and version counter, so an in-place edit of either input repacks.
    """
    key = (id(template_desc), template_desc._version, id(template_valid), template_valid._version,
           dtype, normalize)
    hit = _layouts.get(key)
    if hit is not None and hit[0]() is template_desc and hit[1]() is template_valid:
        return hit[2]
    layout = pack_templates(template_desc, template_valid, dtype, normalize)
    drop = lambda _ref, key=key: _layouts.pop(key, None)  # the packed copy dies with its source
    _layouts[key] = (weakref.ref(template_desc, drop), weakref.ref(template_valid, drop), layout)
    while len(_layouts) > _LAYOUT_CACHE_SIZE:
        _layouts.pop(next(iter(_layouts)))
    return layout


@nb.njit(parallel=True, cache=True, boundscheck=False)
def _mnn_block(bits, col_off, lens, out_rows, neg_mask, lowest, row_idx, row_key, mutual):  # pragma: no cover
    """Row argmax, column argmax and mutual flags of one similarity block, in one pass.

    bits (Ns x C) int32/int16: the float32/bfloat16 similarities reinterpreted as integers;
    block template t owns columns [col_off[t], col_off[t] + lens[t]) and writes row
    ``out_rows[t]`` of row_idx (V x Ns, packed patch index), row_key (V x Ns, the maximum as an
    ordered integer) and mutual (V x Ns). Floats compare like the signed integers
    ``b ^ neg_mask if b < 0 else b`` (sign-magnitude to two's complement); integer max/compare
    vectorises where float select does not. Ties go to the lowest index on both sides.
    ``lowest`` (1,): the smallest key, in the key dtype. Numba widens integer arithmetic to
    int64, so the keys are stored first and compared as read back (native width: 2x the lanes).
    """
    ns = bits.shape[0]
    for t in nb.prange(lens.shape[0]):
        o = col_off[t]
        L = lens[t]
        r = out_rows[t]
        col_key = np.full(L, lowest[0], bits.dtype)
        col_j = np.zeros(L, np.int32)
        key = np.empty(L, bits.dtype)
        for j in range(ns):
            for q in range(L):
                b = bits[j, o + q]
                key[q] = b ^ neg_mask if b < 0 else b
            m = lowest[0]
            jj = np.int32(j)
            for q in range(L):
                k = key[q]
                m = max(m, k)
                up = k > col_key[q]
                col_key[q] = k if up else col_key[q]
                col_j[q] = jj if up else col_j[q]
            # first index of the maximum as a min-reduction: vectorises, unlike an early exit
            best = np.int32(L)
            for q in range(L):
                best = min(best, np.int32(q) if key[q] == m else np.int32(L))
            row_idx[r, j] = best
            row_key[r, j] = m
        for j in range(ns):
            mutual[r, j] = col_j[row_idx[r, j]] == j


def _keys_to_float(key: np.ndarray) -> np.ndarray:
    """Invert the ordered-integer map of :func:`_mnn_block`: (V x Ns) int32/int16 -> float32."""
    neg = np.int32(0x7FFFFFFF) if key.dtype == np.int32 else np.int16(0x7FFF)
    b = np.where(key < 0, key ^ neg, key)
    if key.dtype == np.int16:  # bfloat16 = the high half of a float32
        b = b.astype(np.int32) << 16
    return b.view(np.float32)


def _block_torch(S, off, lens, n, arange_ns):
    """Torch version of :func:`_mnn_block` (any device): (row_idx, sim, mutual), each (c x Ns)."""
    # padded (c x n) view of the packed columns; padding reads column 0 and is masked to -inf
    q = torch.arange(n, device=S.device)
    cols = off[:, None] + q[None]
    pad = q[None] >= lens[:, None]
    S3 = S[:, cols.masked_fill(pad, 0)].masked_fill(pad[None], float("-inf"))  # (Ns x c x n)
    val, row = S3.max(dim=2)
    col = S.max(dim=0).indices  # (C,) scene patch nearest to each template patch
    row = row.T
    return row, val.T.float(), col[off[:, None] + row] == arange_ns[None]


def _chunks(lens: np.ndarray, ns: int, itemsize: int, budget: int, chunk: int | None) -> list[tuple[int, int]]:
    """[start, stop) ranges of packed templates per similarity block (count-sorted input)."""
    if chunk is not None:
        if chunk < 1:
            raise ConfigError(f"chunk must be >= 1 template, got {chunk}")
        return [(i, min(i + chunk, len(lens))) for i in range(0, len(lens), chunk)]
    cols = max(1, budget // (itemsize * max(ns, 1)))
    out, start = [], 0
    while start < len(lens):
        c = max(2, cols // max(int(lens[start]), 1))
        c -= c % 2  # an even count keeps both numba threads busy
        out.append((start, min(start + c, len(lens))))
        start += c
    return out


def mutual_nearest_neighbours(scene_desc: torch.Tensor, template_desc: torch.Tensor,
                              template_valid: torch.Tensor, *, chunk: int | None = None,
                              dtype: torch.dtype = torch.float32, normalize: bool = True,
                              backend: str = "auto") -> MatchResult:
    """Mutual nearest neighbours of ``Ns`` scene patches against all ``V`` templates at once.

    Args:
        scene_desc: (Ns x D) scene patch descriptors.
        template_desc: (V x Nmax x D) template descriptors, padded; rows where ``template_valid``
            is False are ignored (they never match, whatever they contain). Packed once per
            tensor (:func:`pack_templates`, cached by identity): pass the same tensor again.
        template_valid: (V x Nmax) bool.
        chunk: templates per similarity block; None = sized so the block stays in cache.
        dtype: matmul dtype (``torch.bfloat16`` uses AMX on CPU; similarities are then rounded to
            bf16, which creates ties and changes some matches -- see :mod:`geo6dpose.diagnostics.bench_kernels`).
        normalize: L2-normalise both descriptor sets here (cosine similarity). Pass False only if
            the caller already did (saves one pass over the database).
        backend: "auto" (numba reductions on CPU, torch elsewhere), "numba" or "torch".
    Returns:
        :class:`MatchResult` on the descriptors' device.
    """
    if scene_desc.ndim != 2 or template_desc.ndim != 3 or template_desc.shape[2] != scene_desc.shape[1]:
        raise ValueError(f"expected scene (Ns x D) and templates (V x Nmax x D), got "
                         f"{tuple(scene_desc.shape)} and {tuple(template_desc.shape)}")
    if template_valid.shape != template_desc.shape[:2]:
        raise ValueError(f"template_valid {tuple(template_valid.shape)} must be (V x Nmax) = "
                         f"{tuple(template_desc.shape[:2])}")
    if backend not in ("auto", "numba", "torch"):
        raise ConfigError(f"unknown matching backend '{backend}' (auto, numba, torch)")
    lay = _cached_layout(template_desc, template_valid, dtype, normalize)
    return match_layout(scene_desc, lay, chunk=chunk, dtype=dtype, normalize=normalize, backend=backend)


def match_layout(scene_desc: torch.Tensor, lay: TemplateLayout, *, chunk: int | None = None,
                 dtype: torch.dtype = torch.float32, normalize: bool = False, backend: str = "auto") -> MatchResult:
    """:func:`mutual_nearest_neighbours` against an already packed :class:`TemplateLayout`.

    ``lay.desc`` is matched as stored (``normalize`` applies to the scene only); when its dtype
    is narrower than ``dtype`` each chunk is upcast before its matmul.
    """
    if backend not in ("auto", "numba", "torch"):
        raise ConfigError(f"unknown matching backend '{backend}' (auto, numba, torch)")
    if scene_desc.ndim != 2 or lay.desc.shape[1] != scene_desc.shape[1]:
        raise ValueError(f"expected scene (Ns x {lay.desc.shape[1]}), got {tuple(scene_desc.shape)}")
    dev = scene_desc.device
    use_numba = backend == "numba" or (backend == "auto" and dev.type == "cpu")
    if use_numba and dev.type != "cpu":
        raise ConfigError("matching backend 'numba' needs CPU tensors")
    ns, V = scene_desc.shape[0], len(lay.counts)
    convert = lay.desc.dtype != dtype  # storage dtype (e.g. float16) converted chunk by chunk
    s2t = torch.full((V, ns), -1, dtype=torch.int64, device=dev)
    sim = torch.full((V, ns), float("-inf"), dtype=torch.float32, device=dev)
    mutual = torch.zeros((V, ns), dtype=torch.bool, device=dev)
    if ns > 0 and len(lay.order) > 0:
        scene = l2_normalize(scene_desc.float()) if normalize else scene_desc
        scene = scene.to(dtype).contiguous()
        lens_all = np.diff(lay.offsets)
        itemsize = torch.finfo(dtype).bits // 8
        chunks = _chunks(lens_all, ns, itemsize, _BLOCK_BYTES.get(dev.type, _BLOCK_BYTES["cuda"]), chunk)
        # One similarity buffer for all chunks: a fresh multi-MB tensor per chunk would cost page
        # faults and zeroing on every matmul.
        width = max(int(lay.offsets[b] - lay.offsets[a]) for a, b in chunks)
        block = torch.empty(ns * width, dtype=dtype, device=dev)
        tbuf = torch.empty(width * lay.desc.shape[1], dtype=dtype, device=dev) if convert else None
        if use_numba:
            nb_dtype = np.int32 if dtype == torch.float32 else np.int16
            neg = nb_dtype(0x7FFFFFFF if nb_dtype == np.int32 else 0x7FFF)
            lowest = np.array([np.iinfo(nb_dtype).min], nb_dtype)
            row_idx = np.zeros((len(lay.order), ns), np.int32)
            row_key = np.zeros((len(lay.order), ns), nb_dtype)
            mut = np.zeros((len(lay.order), ns), np.bool_)
        else:
            arange_ns = torch.arange(ns, device=dev)
            row_t = torch.empty((len(lay.order), ns), dtype=torch.int64, device=dev)
            sim_t = torch.empty((len(lay.order), ns), dtype=torch.float32, device=dev)
            mut_t = torch.empty((len(lay.order), ns), dtype=torch.bool, device=dev)
        for a, b in chunks:
            o0, o1 = int(lay.offsets[a]), int(lay.offsets[b])
            tmpl = lay.desc[o0:o1]
            if convert:
                tmpl = tbuf[: tmpl.numel()].view(tmpl.shape).copy_(tmpl)
            S = torch.mm(scene, tmpl.T, out=block[: ns * (o1 - o0)].view(ns, o1 - o0))
            if use_numba:
                if dtype == torch.float32:
                    bits = S.numpy().view(np.int32)
                elif dtype == torch.bfloat16:  # numpy has no bfloat16, but its bits view as int16
                    bits = S.view(torch.int16).numpy()
                else:
                    raise ConfigError(f"numba matching supports float32 and bfloat16, not {dtype}")
                _mnn_block(bits, lay.offsets[a:b] - o0, lens_all[a:b], np.arange(a, b), neg, lowest,
                           row_idx, row_key, mut)
            else:
                off = torch.from_numpy(lay.offsets[a:b] - o0).to(dev)
                lens = torch.from_numpy(lens_all[a:b]).to(dev)
                r, s, m = _block_torch(S, off, lens, int(lens_all[a:b].max()), arange_ns)
                row_t[a:b], sim_t[a:b], mut_t[a:b] = r, s, m
        if use_numba:
            row_t = torch.from_numpy(row_idx).long()
            sim_t = torch.from_numpy(_keys_to_float(row_key))
            mut_t = torch.from_numpy(mut)
        order = torch.from_numpy(lay.order).to(dev)
        s2t[order] = row_t if lay.rows is None else lay.rows.index_select(0, order).gather(1, row_t)
        sim[order] = sim_t
        mutual[order] = mut_t
    count = mutual.sum(1)
    mean_sim = torch.where(mutual, sim, torch.zeros((), device=dev)).sum(1) / count.clamp_min(1)
    return MatchResult(count, mean_sim.float(), s2t, mutual, sim)


def template_scores(match: MatchResult, n_scene: int, gamma: float = 0.3) -> torch.Tensor:
    """score_i = gamma C_i / N_s + (1 - gamma) s_i, shape (V,); 0 coverage when ``n_scene`` is 0."""
    coverage = match.count.float() / max(int(n_scene), 1)
    return gamma * coverage + (1.0 - gamma) * match.mean_sim


def top_k_templates(scores: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (k',) int64 of the ``k' = min(k, V)`` best scores, descending; ties by lower index."""
    if k < 0:
        raise ConfigError(f"top-k must be >= 0, got {k}")
    order = torch.sort(-scores.float(), stable=True).indices
    return order[: min(int(k), scores.shape[0])].long()


def correspondences(match: MatchResult, template_index: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mutual matches of one template: (scene_patch_idx (C,), template_patch_idx (C,)) int64."""
    scene_idx = torch.nonzero(match.mutual[template_index], as_tuple=True)[0]
    return scene_idx, match.scene_to_template[template_index, scene_idx]
