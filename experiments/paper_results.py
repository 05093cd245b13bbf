"""The study's own numbers: Tables 3-5 (section 4.1), standard deviation of the trunk acceleration.

Transcribed from /work/shared/seeds/000_d7ca5cdccecd909d.txt ("Table 3. Standard deviation of the PPO2
training results", "Table 4 ... TRPO ...", "Table 5 ... A2C ..."). Units: m/s^2 (the study's IMU
accelerometer). Columns Acc (x), Acc (y), Acc (z) and Average (the mean of the three; checked in
tests/test_sweep.py). The study's "Original" row is the unprocessed sensor window, our `raw`
preprocessing; "Fuzzy (type A)" / "Fuzzy (type B)" are our `fuzzy_a` / `fuzzy_b`. The study's PPO2 is
stable-baselines' PPO, our `ppo`.

The claims of section 4.1 ("Tables 3-5 present comparisons ...") that the sweep tests are listed in
CLAIMS; `experiments.claims.claim_verdicts` computes their verdicts from numbers.
"""

from __future__ import annotations

ALGOS = ("ppo", "trpo", "a2c")  # the study's table order: Table 3 PPO2, Table 4 TRPO, Table 5 A2C
PREPROCESSINGS = ("raw", "wavelet", "fuzzy_a", "fuzzy_b")  # the rows' order in every table

ALGO_LABELS = {"ppo": "PPO (the study's PPO2)", "trpo": "TRPO", "a2c": "A2C"}
METHOD_LABELS = {"raw": "Original", "wavelet": "Wavelet", "fuzzy_a": "Fuzzy (type A)", "fuzzy_b": "Fuzzy (type B)"}
TABLE_NUMBERS = {"ppo": 3, "trpo": 4, "a2c": 5}

# PAPER_TABLES[algo][preprocessing] = (Acc (x), Acc (y), Acc (z), Average), m/s^2, as printed.
PAPER_TABLES: dict[str, dict[str, tuple[float, float, float, float]]] = {
    "ppo": {  # Table 3
        "raw": (0.831738, 0.976809, 2.026566, 1.278371),
        "wavelet": (0.836231, 0.950575, 1.879724, 1.222177),
        "fuzzy_a": (0.941108, 0.949982, 2.223176, 1.371422),
        "fuzzy_b": (0.954038, 0.924239, 2.244834, 1.37437),
    },
    "trpo": {  # Table 4
        "raw": (0.837712, 0.948297, 2.090171, 1.29206),
        "wavelet": (0.858179, 0.947015, 1.949353, 1.251516),
        "fuzzy_a": (0.858042, 0.941204, 2.027458, 1.275568),
        "fuzzy_b": (0.867374, 0.917111, 1.88454, 1.223008),
    },
    "a2c": {  # Table 5
        "raw": (0.866369, 0.954105, 2.082494, 1.300989),
        "wavelet": (0.87761, 0.943818, 1.988894, 1.270108),
        "fuzzy_a": (0.922181, 0.920244, 2.012963, 1.285129),
        "fuzzy_b": (0.936362, 0.946044, 1.969335, 1.283914),
    },
}

# The claims of section 4.1, in the paper's words and as tested (on the Average column).
CLAIMS = (
    ("wavelet_lowers_all",
     "Wavelet lowers the std (Average) for every algorithm",
     "\"the standard deviation of each algorithm decreased after wavelet transform\"",
     "for each algorithm: Wavelet < Original"),
    ("fuzzy_raises_ppo",
     "Fuzzification raises PPO's std",
     "\"that of PPO2 increased\"",
     "PPO: Fuzzy (type A) > Original and Fuzzy (type B) > Original"),
    ("fuzzy_lowers_trpo_a2c",
     "Fuzzification lowers TRPO's and A2C's std",
     "\"the standard deviations of TRPO and A2C decreased\"",
     "TRPO and A2C: Fuzzy (type A) < Original and Fuzzy (type B) < Original"),
    ("ppo_wavelet_lowest",
     "PPO + wavelet is the lowest of all",
     "\"The standard deviation of PPO2 with wavelet transform was the lowest\"",
     "PPO + Wavelet < every other algorithm x preprocessing cell"),
    ("trpo_fuzzy_b_among_best",
     "TRPO + fuzzy type B is among the best",
     "\"the training data of the fuzzy membership function (type B) and TRPO were both satisfactory\"",
     "TRPO + Fuzzy (type B) is in the best quarter of the cells (top 3 of 12)"),
)
