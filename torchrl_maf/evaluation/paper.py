"""The paper's published numbers (IDDPG-MAF paper, Tables 2-4 and the ablation), in %.

Kept beside ours in every report table. Methods are keyed by the normalised names the report
uses (:func:`torchrl_maf.evaluation.report.method_key`).
"""

from __future__ import annotations

__all__ = ["TABLE2", "TABLE3", "TABLE4", "ABLATION", "PAPER_METHOD"]

#: normalised method key -> the paper's row label
PAPER_METHOD = {
    "fmt": "FMT",
    "ddpg": "DDPG",
    "iddpg": "IDDPG",
    "iddpg_maf": "IDDPG-MAF",
    "maf_full": "IDDPG-MAF",
}

#: (n_aircraft, paper method) -> (aircraft LOS, storm LOS, goal reach), %
TABLE2 = {
    (4, "FMT"): (6, 1, 93),
    (4, "DDPG"): (0, 3, 97),
    (4, "IDDPG"): (0, 1, 99),
    (4, "IDDPG-MAF"): (0, 0, 100),
    (6, "FMT"): (12, 1, 87),
    (6, "DDPG"): (2, 8, 90),
    (6, "IDDPG"): (0, 2, 98),
    (6, "IDDPG-MAF"): (0, 1, 99),
    (8, "FMT"): (17, 1, 82),
    (8, "DDPG"): (1, 15, 84),
    (8, "IDDPG"): (0, 5, 95),
    (8, "IDDPG-MAF"): (0, 1, 99),
}

#: preset -> (airspace side NM, n_aircraft, IDDPG-MAF goal reach %)
TABLE3 = {
    "scale-200": (200, 5, 99),
    "scale-300": (300, 12, 100),
    "scale-400": (400, 20, 99),
    "scale-500": (500, 30, 99),
    "scale-600": (600, 45, 99),
}

#: sigma -> (aircraft LOS %, storm LOS %, goal reach %, distance ratio mean, SD), IDDPG-MAF
TABLE4 = {
    0.0: (1.0, 0.0, 99.0, 1.33, 0.32),
    0.1: (1.5, 0.5, 98.0, 1.34, 0.33),
    0.2: (2.5, 0.5, 97.0, 1.33, 0.33),
    0.3: (2.0, 1.5, 96.5, 1.35, 0.33),
    0.4: (3.0, 2.0, 95.0, 1.36, 0.35),
    0.5: (1.5, 3.0, 95.5, 1.40, 0.33),
    0.6: (1.0, 5.0, 94.0, 1.47, 0.35),
    0.7: (3.0, 6.0, 91.0, 1.47, 0.39),
    0.8: (3.0, 4.5, 92.5, 1.59, 0.40),
    0.9: (5.5, 10.5, 84.0, 1.55, 0.46),
    1.0: (7.5, 17.5, 75.0, 1.64, 0.47),
}

#: ablation variant -> (aircraft LOS, storm LOS, goal reach, distance ratio, SD); None where
#: the paper gives no number
ABLATION = {
    "maf_h1": (None, None, None, None, None),
    "maf_h2": (None, None, None, None, None),
    "maf_h3": (None, 8.0, None, None, None),
    "maf_full": (0.0, 1.0, 99.0, 1.08, 0.13),
}
