"""Honest labels: what a caption or a row label may claim, given what the run behind it used.

Three claims are checked, because they are the ones a reader takes as "this is the paper's
result": the word *reproduced*, a detector name (*CNOS*) and a backbone name (*DINO*, *DINOv2b*,
``dinov2_vitb14`` ...). A run may make them only when it did what they say:

* *reproduced*: the paper's kind of backbone (a DINO model with its weights) on the full data;
* *CNOS*: the instance masks came from a CNOS-format detections file (protocol ``cnos-*``);
* a DINO name: the backbone was that DINO model (not the weight-free classical descriptor).

Text about something else is not a claim and is removed before the check: what the paper did
(``paper: ...``, ``the paper's ...``), what a row stands in for (``(stand-in for DINOv2-B)``) and
negations or conditions (``no CNOS detections``, ``not DINO``, ``unless DINOv2-B weights are
installed``). :func:`label_problems` returns one sentence per false claim (empty = honest).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Iterable

from geo6dpose.features.backbones import BACKBONES, CLASSICAL


def backbone_title(name: str) -> str:
    """The printed name of backbone ``name`` (its spec's title; unknown names as they are)."""
    spec = BACKBONES.get(name)
    return spec.title if spec is not None and spec.title else name

PROTOCOL_TITLES = {"gt": "GT masks", "cnos-tgt": "CNOS-tgt detections", "cnos-conf": "CNOS-conf detections",
                   "cnos-count": "CNOS-count detections"}

_REPRODUCED = re.compile(r"\breproduc\w*", re.I)
_CNOS = re.compile(r"\bCNOS[\w\-]*", re.I)
_DINO = re.compile(r"\bDINO[\w\-]*", re.I)
# spans that talk about the paper, about what a row replaces, or negate/condition a name
_NOT_CLAIMS = [
    re.compile(r"\(\s*stand-in for[^)]*\)", re.I),
    re.compile(r"\bstand-in for\s+\S+", re.I),
    re.compile(r"\bpaper(?:'s\b|:)[^;\n]*|\b(?:the|its)\s+paper\b[^;\n]*", re.I),
    re.compile(r"\b(?:no|not|without|instead of|unless|if|until|once)\s+(?:the\s+|any\s+|a\s+)?[\w\-]+", re.I),
]


@dataclass(frozen=True)
class RunFacts:
    """What a run (or the runs behind one caption) actually used.

    backbones: backbone names (``dinov2_vitb14``, ``classical`` ...) of the runs that were done;
    protocols: ``gt`` / ``cnos-tgt`` / ``cnos-conf``; subset: ``tiny`` or ``full``.
    """

    backbones: frozenset[str]
    protocols: frozenset[str]
    subset: str

    @classmethod
    def of(cls, backbones: Iterable[str], protocols: Iterable[str], subset: str) -> "RunFacts":
        return cls(frozenset(backbones), frozenset(protocols), subset)

    @property
    def dino(self) -> bool:
        return any(b != CLASSICAL for b in self.backbones)

    @property
    def cnos(self) -> bool:
        return any(p.startswith("cnos") for p in self.protocols)


def claims(text: str) -> str:
    """``text`` without the spans that are not claims about this run (see the module docstring)."""
    for pat in _NOT_CLAIMS:
        text = pat.sub(" ", text)
    return text


def label_problems(text: str, facts: RunFacts) -> list[str]:
    """Sentences naming each claim of ``text`` that ``facts`` do not support (empty = honest)."""
    c = claims(text)
    out = []
    if _REPRODUCED.search(c) and not (facts.dino and facts.subset == "full"):
        out.append(f"{text!r} says 'reproduced', but the run used "
                   f"{'the ' + facts.subset + ' subset' if facts.subset != 'full' else 'no DINO backbone'}")
    if _CNOS.search(c) and not facts.cnos:
        out.append(f"{text!r} names CNOS, but the masks came from {', '.join(sorted(facts.protocols)) or 'nothing'}")
    if _DINO.search(c) and not facts.dino:
        out.append(f"{text!r} names a DINO backbone, but the run used {', '.join(sorted(facts.backbones)) or 'none'}")
    return out


def standin_row(row: str, replaced: str, backbone: str = CLASSICAL) -> str:
    """The label of a row re-run with ``backbone`` in place of ``replaced`` (a DINO backbone).

    ``"Geo6DPose DINOv2b-256 L9 a25d60 k15"`` -> ``"Geo6DPose classical-256 a25d60 k15 (stand-in for
    DINOv2-B)"``: the DINO token becomes the backbone actually run, the layer (a DINO setting)
    goes, and the replaced model is named only as what the row stands in for.
    """
    short = backbone
    words = []
    for w in row.split():
        if _DINO.match(w):
            words.append(short + (w[w.index("-"):] if "-" in w else ""))
        elif re.fullmatch(r"L\d+", w):
            continue
        else:
            words.append(w)
    if short not in words and not any(w.startswith(short + "-") for w in words):
        words.append(short)
    return " ".join(words) + f" (stand-in for {backbone_title(replaced)})"


def describe_runs(facts: RunFacts) -> str:
    """``"tiny subset, GT masks, classical backbone"``: what a set of runs used, in words."""
    protos = ", ".join(PROTOCOL_TITLES.get(p, p) for p in sorted(facts.protocols)) or "no runs"
    names = sorted(facts.backbones)
    bbs = ", ".join(backbone_title(b) for b in names) or "no backbone"
    weight_free = " (weight-free)" if names == [CLASSICAL] else ""
    return f"{facts.subset} subset, {protos}, {bbs} backbone{weight_free}"
