"""SP-SLAM, the method: tensors, frames, poses, configs and state dicts (no CLI)."""

import os

# GNU OpenMP's idle worker threads spin after every parallel region by default; in the SLAM loop
# (hundreds of small torch operations per iteration on 2 cores) the spinning thread takes the
# core the next operation needs: mapping iterations measured 72 -> 58 ms with passive waiting.
# Effective only when set before torch is first imported; an explicit setting is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
