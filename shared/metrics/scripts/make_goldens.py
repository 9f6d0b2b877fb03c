#!/usr/bin/env python3
"""Golden values of the freespace metrics, computed once with scikit-learn.

Writes ../tests/fixtures/goldens.json, which the Rust tests read (they need no Python).
Run it again only when a case is added or scikit-learn changes its definitions:

    python3 -m venv /tmp/skv && /tmp/skv/bin/pip install numpy scikit-learn
    /tmp/skv/bin/python shared/metrics/scripts/make_goldens.py

Scores are float32, as occ's forecasts are, so log_loss clips with float32's eps.
F1 predicts free when score > 0.5 (strictly), the convention of occ-metrics.
"""

import json
import warnings
from pathlib import Path

import numpy as np
import sklearn
from sklearn.metrics import average_precision_score, f1_score, log_loss

OUT = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "goldens.json"


def make_cases():
    rng = np.random.default_rng(20220101)
    yield "by_hand", [1, 0, 1, 1, 0], [0.9, 0.8, 0.7, 0.3, 0.2], None
    yield "ties_in_scores", [1, 0, 1, 0, 1, 0, 0, 1], [0.7, 0.7, 0.5, 0.5, 0.5, 0.2, 0.2, 0.9], None
    yield "all_tied", [1, 0, 0, 1, 0], [0.5] * 5, None
    yield "all_positive", [1, 1, 1, 1], [0.2, 0.6, 0.9, 0.5], None
    yield "all_negative", [0, 0, 0, 0], [0.2, 0.6, 0.9, 0.5], None
    yield "all_negative_none_predicted", [0, 0, 0], [0.1, 0.5, 0.3], None
    yield "perfect", [1, 0, 1, 0, 0, 1], [1.0, 0.0, 1.0, 0.0, 0.0, 1.0], None
    yield "perfect_soft", [1, 0, 1, 0], [0.8, 0.3, 0.7, 0.1], None
    yield "inverted", [1, 0, 1, 0], [0.0, 1.0, 0.2, 0.9], None
    yield "threshold_exactly_half", [1, 1, 0, 0], [0.5, 0.51, 0.5, 0.49], None
    n = 64
    labels = (rng.random(n) < 0.4).astype(int).tolist()
    scores = np.round(rng.random(n), 2).astype(np.float32).tolist()  # rounding makes ties
    mask = (rng.random(n) < 0.6).tolist()
    yield "random_64_masked", labels, scores, mask
    n = 300
    labels = (rng.random(n) < 0.7).astype(int)
    scores = np.clip(0.3 * labels + 0.8 * rng.random(n) - 0.05, 0.0, 1.0).astype(np.float32)
    yield "random_300", labels.tolist(), scores.tolist(), None


def main():
    out = {
        "generator": "shared/metrics/scripts/make_goldens.py",
        "sklearn_version": sklearn.__version__,
        "numpy_version": np.__version__,
        "conventions": {
            "bce": "log_loss(labels, float32 scores, labels=[0, 1]); clip eps = finfo(float32).eps",
            "f1": "f1_score(labels, scores > 0.5), default zero_division",
            "ap": "average_precision_score(labels, scores)",
        },
        "cases": [],
    }
    for name, labels, scores, mask in make_cases():
        y = np.asarray(labels, dtype=int)
        s = np.asarray(scores, dtype=np.float32)
        if mask is not None:
            m = np.asarray(mask, dtype=bool)
            y, s = y[m], s[m]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # zero-division and no-positive warnings
            bce = log_loss(y, s, labels=[0, 1])
            f1 = f1_score(y, s > 0.5)
            ap = average_precision_score(y, s)
        out["cases"].append(
            {
                "name": name,
                "labels": [bool(v) for v in labels],
                # float32 values written exactly (a float64 repr round-trips them).
                "scores": [float(np.float32(v)) for v in scores],
                "mask": mask,
                "bce": float(bce),
                "f1": float(f1),
                "ap": float(ap),
            }
        )
    OUT.parent.mkdir(parents=True, exist_ok=True)
    cases = out.pop("cases")
    cases_json = ",\n  ".join(json.dumps(c) for c in cases)
    head = json.dumps(out, indent=1)[:-2]  # drop the closing "\n}"
    OUT.write_text(f'{head},\n "cases": [\n  {cases_json}\n ]\n}}\n')
    print(f"wrote {len(cases)} cases to {OUT}")


if __name__ == "__main__":
    main()
