"""The paper's reported numbers (arXiv 2604.19536, Tables I and III), for tables and checks."""

from __future__ import annotations

# Real-robot rows of Table I (40 runs per navigator).
PAPER_ROWS: dict[str, dict[str, dict[str, float]]] = {
    "streamvln": {
        "native": {"n_round": 7.60, "t_execution": 34.66, "t_wait": 7.32, "t_episode": 41.98,
                   "eta_wait": 0.174, "n_pause": 6.75, "l_infer": 0.81, "l_gap": 0.96,
                   "l_exec": 4.56, "l_total": 5.52},
        "livevln": {"n_round": 14.80, "t_execution": 35.08, "t_wait": 1.63, "t_episode": 36.71,
                    "eta_wait": 0.044, "n_pause": 0.80, "l_infer": 0.52, "l_gap": 0.11,
                    "l_exec": 2.37, "l_total": 2.48},
    },
    "navida": {
        "native": {"n_round": 9.75, "t_execution": 24.26, "t_wait": 10.64, "t_episode": 34.90,
                   "eta_wait": 0.305, "n_pause": 9.25, "l_infer": 0.97, "l_gap": 1.09,
                   "l_exec": 2.49, "l_total": 3.58},
        "livevln": {"n_round": 18.25, "t_execution": 25.17, "t_wait": 2.89, "t_episode": 28.06,
                    "eta_wait": 0.103, "n_pause": 1.20, "l_infer": 0.61, "l_gap": 0.16,
                    "l_exec": 1.38, "l_total": 1.54},
    },
}

# NaVIDA ablation (Table III): R2R val_unseen SR, rounds, waiting ratio, pauses.
PAPER_ABLATION: dict[str, dict[str, float]] = {
    "blocking": {"sr": 61.4, "n_round": 9.75, "eta_wait": 0.305, "n_pause": 9.25},
    "blocking-more-rounds": {"sr": 61.0, "n_round": 18.50, "eta_wait": 0.522, "n_pause": 17.75},
    "livevln": {"sr": 59.9, "n_round": 18.25, "eta_wait": 0.103, "n_pause": 1.20},
    "livevln-no-tail": {"sr": 57.6, "n_round": 16.50, "eta_wait": 0.156, "n_pause": 2.25},
    "livevln-fixed": {"sr": 60.3, "n_round": 19.75, "eta_wait": 0.184, "n_pause": 3.00},
}

# Which profile reproduces which navigator's native row.
CALIBRATED_PROFILES = {"streamvln-g1": "streamvln", "navida-g1": "navida"}
CALIBRATION_METRICS = ("n_round", "t_wait", "eta_wait", "n_pause", "t_episode")

# Which of our runtimes each paper row is measured beside. The paper's StreamVLN real-robot
# LiveVLN row used a fixed two-action guard, so it sits beside livevln-fixed (k=2), not beside
# the adaptive livevln; its NaVIDA row is the adaptive rule.
PAPER_PAIRS: dict[str, dict[str, tuple[str, str]]] = {
    "streamvln": {"native": ("blocking", "native"),
                  "livevln": ("livevln-fixed", "livevln (k=2)")},
    "navida": {"native": ("blocking", "native"), "livevln": ("livevln", "livevln")},
}

# Our ablation rows beside the paper's Table III (no paper numbers).
OUR_ABLATIONS = ("livevln-step-backup", "livevln-no-backup")
