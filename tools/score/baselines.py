"""Published numbers the reports and charts compare against (OVAL-Prompt paper, Tong et al. 2024).

UMD: Table I (weighted F-measure, full-image protocol) and the ablation table. AGD20K: the KLD/SIM/NSS
table, whose non-OVAL rows the paper took from LOCATE (Li et al. 2023).
"""

from __future__ import annotations

# Row order of the paper's Table I.
UMD_TASK_ORDER = ("grasp", "wrap-grasp", "cut", "contain", "support", "scoop", "pound")
UMD_TASK_LABELS = {
    "grasp": "Grasp",
    "wrap-grasp": "W-Grasp",
    "cut": "Cut",
    "contain": "Contain",
    "support": "Support",
    "scoop": "Scoop",
    "pound": "Pound",
}


def _umd(values: str) -> dict[str, float]:
    nums = [float(v) for v in values.split()]
    row = dict(zip(UMD_TASK_ORDER, nums[:7], strict=True))
    row["average"] = nums[7]
    return row


# Table I: per affordance in UMD_TASK_ORDER, then the average.
UMD_TABLE1: dict[str, dict[str, float]] = {
    "HMP": _umd("0.367 0.373 0.415 0.810 0.643 0.524 0.767 0.557"),
    "DeepLab": _umd("0.620 0.730 0.600 0.900 0.600 0.800 0.880 0.733"),
    "AffordanceNet": _umd("0.731 0.814 0.762 0.833 0.821 0.793 0.836 0.799"),
    "Attention-CNN": _umd("0.784 0.822 0.761 0.840 0.844 0.862 0.847 0.823"),
    "RelaNet": _umd("0.737 0.824 0.755 0.941 0.866 0.802 0.879 0.829"),
    "GSE": _umd("0.779 0.840 0.776 0.924 0.893 0.856 0.918 0.855"),
    "OVAL-Prompt": _umd("0.650 0.718 0.823 0.688 0.538 0.753 0.809 0.711"),
}

# The ablation table (same metric; the paper lists it in another row order, stored here by name).
UMD_ABLATION: dict[str, dict[str, float]] = {
    "VLM only": {
        "grasp": 0.002,
        "cut": 0.013,
        "scoop": 0.062,
        "contain": 0.0,
        "pound": 0.0,
        "support": 0.0,
        "wrap-grasp": 0.0,
        "average": 0.011,
    },
    "No re-prompting": {
        "grasp": 0.498,
        "cut": 0.401,
        "scoop": 0.345,
        "contain": 0.437,
        "pound": 0.317,
        "support": 0.436,
        "wrap-grasp": 0.312,
        "average": 0.392,
    },
}


def _agd(values: str) -> dict[str, dict[str, float]]:
    k1, s1, n1, k2, s2, n2 = (float(v) for v in values.split())
    return {"seen": {"KLD": k1, "SIM": s1, "NSS": n1}, "unseen": {"KLD": k2, "SIM": s2, "NSS": n2}}


# AGD20K table: split -> metric -> value.
AGD20K_TABLE: dict[str, dict[str, dict[str, float]]] = {
    "EIL": _agd("1.931 0.285 0.522 2.167 0.227 0.330"),
    "SPA": _agd("5.528 0.221 0.357 7.425 0.169 0.262"),
    "TS-CAM": _agd("1.842 0.260 0.336 2.104 0.201 0.151"),
    "Hotspots": _agd("1.773 0.278 0.615 1.994 0.237 0.577"),
    "Cross-View-AG": _agd("1.538 0.334 0.927 1.787 0.285 0.829"),
    "Cross-View-AG+": _agd("1.489 0.342 0.981 1.765 0.279 0.882"),
    "AffCorrs": _agd("1.407 0.359 1.026 1.618 0.348 1.021"),
    "LOCATE": _agd("1.226 0.401 1.177 1.405 0.372 1.157"),
    "OVAL-Prompt": _agd("10.649 0.339 1.044 8.832 0.365 0.925"),
}

# Lower is better for KLD, higher for SIM and NSS.
AGD20K_HIGHER_IS_BETTER = {"KLD": False, "SIM": True, "NSS": True}
