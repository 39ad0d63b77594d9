"""The probe of results/README.md ("The imitable hold"): fine-tuning data for one task under an earlier
hold design, for single-task FT to be trained on it and scored in closed loop.

    python results/hold/probe_holds.py B push-v3 /tmp/data/B
    python finetune.py --method ft --tasks push-v3 --data /tmp/data/B --out results/hold/probe/B \
        --pretrained results/small/model.pt --no-bf16 --eval-every 0 --eval-episodes 40

A: the hold before (PD to the hand's place at the first success): collect.py at commit 73c771d.
B: collect.HoldingExpert's settle (the expert goes on while the object creeps nearer its goal),
   then that PD (gain 25, damping 100) to the hand's place at the hold's start.
C: collect.HoldingExpert as it is (settle, then damping alone): `python collect.py --tasks T`.
D: C plus a weak pull back to the hand's place at the hold's start (gain 5).
"""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import collect  # noqa: E402


class SettleThenPD(collect.HoldingExpert):
    def act(self, obs, info):
        was = self.holding
        a = super().act(obs, info)
        if not self.holding:
            return a
        hand, before = obs[:3], obs[18:21]
        if not was:
            self.at = hand.copy()
        return np.append(np.clip(25.0 * (self.at - hand) - 100.0 * (hand - before), -1, 1),
                         self.grip)


class Anchored(collect.HoldingExpert):
    def act(self, obs, info):
        was = self.holding
        a = super().act(obs, info)
        if self.holding and not self.beyond:
            if not was:
                self.anchor = obs[:3].copy()
            a[:3] = np.clip(a[:3] + 5.0 * (self.anchor - obs[:3]), -1, 1)
        return a


if __name__ == "__main__":
    variant, task, out = sys.argv[1:4]
    assert variant in "BD", "A: collect.py at 73c771d; C: collect.py as it is"
    collect.HoldingExpert = SettleThenPD if variant == "B" else Anchored
    collect.main(["--tasks", task, "--out", out])
