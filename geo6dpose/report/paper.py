"""The paper's published numbers (Geo6DPose, Tables 1-6), shown beside this project's runs.

Transcribed from ``shared/paper/geo6dpose.tex``; AR in percent, time in seconds per image.
Every table in the book labels these as "paper" values; nothing here is ever used as a result.
"""
from __future__ import annotations

from geo6dpose.bop.dataset import DATASET_SPECS

# The paper's dataset columns: the BOP core datasets in their table order (facts on the dataset spec).
DATASETS = tuple(DATASET_SPECS)
DATASET_TITLES = {d: s.title for d, s in DATASET_SPECS.items()}

# Table 1: coarse methods on the 7 core datasets (AR per dataset, average, time s).
TABLE1 = {
    "GigaPose": {"input": "RGB", "gpu": "V100", "train_free": False,
                 "ar": (29.6, 26.4, 30.0, 22.3, 17.5, 34.1, 27.8), "avg": 26.8, "time": 0.38},
    "PicoPose": {"input": "RGB", "gpu": "3090", "train_free": False,
                 "ar": (46.3, 39.7, 53.6, 36.4, 31.0, 66.5, 58.7), "avg": 47.5, "time": 0.51},
    "Geo6DPose": {"input": "RGB-D", "gpu": "A4000", "train_free": True,
                  "ar": (55.2, 47.8, 66.3, 43.0, 40.2, 68.9, 59.8), "avg": 53.7, "time": 0.92},
    "FoundPose": {"input": "RGB", "gpu": "P100", "train_free": True,
                  "ar": (39.7, 33.8, 46.9, 23.9, 20.4, 50.8, 45.2), "avg": 37.3, "time": 1.69},
    "FreeZeV2 (with ICP)": {"input": "RGB-D", "gpu": "A40", "train_free": True,
                            "ar": (69.4, 56.3, 93.5, 54.5, 60.0, 76.9, 87.4), "avg": 64.0, "time": 1.5},
    "ZS6D": {"input": "RGB", "gpu": "-", "train_free": True,
             "ar": (29.8, 21.0, None, None, None, None, 32.4), "avg": None, "time": None},
    "DZOP": {"input": "RGB", "gpu": "-", "train_free": True,
             "ar": (32.8, 26.7, None, None, None, None, 45.2), "avg": None, "time": None},
}

# Table 2: detection-prior protocols (AR per dataset, average).
TABLE2 = {
    "cnos-conf": (47.2, 45.1, 67.5, 43.0, 41.7, 58.3, 59.6, 51.8),
    "cnos-tgt": (55.2, 47.8, 66.3, 43.0, 40.2, 68.9, 59.8, 53.7),
    "gt": (52.7, 78.4, 76.2, 49.2, None, None, 58.3, None),
    "FoundPose-GT": (45.6, 53.1, 57.1, 30.6, None, None, 50.9, None),
}

# Table 3 (LM-O, CNOS masks). Baseline: 618 templates (20/60), top-15, layer 12 unless stated.
# (backbone, pca (None = no PCA), layer, AR, t)
TABLE3_PCA = [
    ("dinov3_vits16", 64, 12, 41.1, 0.93), ("dinov3_vits16", 128, 12, 46.2, 0.95), ("dinov3_vits16", None, 12, 48.9, 1.05),
    ("dinov3_vitb16", 128, 12, 49.3, 1.03), ("dinov3_vitb16", 256, 12, 51.1, 1.10), ("dinov3_vitb16", None, 12, 52.5, 1.33),
    ("dinov2_vits14", 128, 12, 44.7, 0.96), ("dinov2_vits14", None, 12, 48.7, 1.09),
    ("dinov2_vitb14", 256, 12, 53.0, 1.15), ("dinov2_vitb14", None, 12, 53.6, 1.41),
]
TABLE3_LAYER = [
    ("dinov3_vits16", 128, 12, 46.2, 0.95), ("dinov3_vits16", 128, 11, 49.2, 0.96), ("dinov3_vits16", 128, 9, 49.6, 0.98),
    ("dinov3_vitb16", 256, 12, 51.1, 1.10), ("dinov3_vitb16", 256, 11, 47.6, 1.08), ("dinov3_vitb16", 256, 9, 53.2, 1.12),
    ("dinov2_vits14", 128, 12, 44.7, 0.96), ("dinov2_vits14", 128, 9, 51.7, 1.00),
    ("dinov2_vitb14", 128, 9, 52.6, 1.11), ("dinov2_vitb14", 256, 9, 55.7, 1.18),
]

# Table 4 (LM-O, CNOS): (backbone, pca, alpha, delta, N_V, AR, t); layer 9.
TABLE4 = [
    ("dinov2_vits14", 128, 15, 45, 1464, 53.1, 1.80), ("dinov2_vits14", 128, 30, 60, 270, 49.1, 0.73),
    ("dinov2_vits14", 128, 45, 60, 120, 43.6, 0.53), ("dinov2_vitb14", 256, 25, 60, 396, 55.2, 0.95),
    ("dinov2_vitb14", 256, 30, 45, 360, 53.7, 0.90), ("dinov2_vitb14", 128, 30, 45, 360, 50.7, 0.85),
]

# Table 5 (LM-O, CNOS): (backbone, pca, N_V, dense_k (None = no pre-filter), sparse_k, AR, t).
TABLE5 = [
    ("dinov2_vits14", 128, 270, None, 20, 49.6, 0.75), ("dinov2_vits14", 128, 270, 30, 15, 48.6, 1.10),
    ("dinov2_vits14", 128, 270, 20, 10, 47.8, 0.98), ("dinov2_vits14", 128, 270, None, 1, 31.0, 0.47),
    ("dinov2_vitb14", 256, 396, None, 10, 53.6, 0.86), ("dinov2_vitb14", 256, 396, None, 5, 52.7, 0.79),
    ("dinov2_vitb14", 256, 396, None, 1, 41.0, 0.73), ("dinov2_vitb14", 128, 360, None, 10, 49.5, 0.78),
]

# Table 6 (LM-O, CNOS): (backbone, pca, N_V, k, selector, AR, t).
TABLE6 = [
    ("dinov2_vitb14", 256, 396, 15, "max_inliers", 53.2, 0.87),
    ("dinov2_vitb14", 256, 396, 15, "wae", 55.2, 0.95),
]

# Figures 1 and 4: peer methods' published (AR, time s) on LM-O with CNOS masks (Fig. 4 text)
# and averaged over the 7 datasets (Fig. 1 = Table 1 averages).
FIG4_PEERS_LMO = {"FoundPose": (39.7, 2.16), "PicoPose": (46.3, 0.66), "GigaPose": (29.6, 0.64)}

# Sec. 3.3 design: (alpha, delta) -> N_V as the paper states them.
TEMPLATE_COUNTS = {(25, 60): 396, (15, 45): 1464, (20, 60): 618, (30, 60): 270, (30, 45): 360, (45, 60): 120}

# Supplementary material, Fig. "LM-O": the images the paper discusses by name, with what it says went
# wrong there (LM-O object id, its name, the paper's explanation), in the paper's order.
NAMED_LMO_IMAGES = {
    (2, 124): ((1, "ape", "misaligned: a challenging viewpoint (ambiguous contours or self-occlusion)"),),
    (2, 221): ((10, "egg tray", "misaligned: a challenging viewpoint (ambiguous contours or self-occlusion)"),),
    (2, 903): ((6, "cat", "misaligned: a challenging viewpoint (ambiguous contours or self-occlusion)"),
               (11, "glue bottle", "fallback: depth in the mask too sparse for matching; best template at the "
                                   "median depth, centred in the mask")),
}
