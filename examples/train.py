"""Train S4DM, the stock Decision Transformer or BC on an offline-RL dataset: `hf-s4dm train` as a script.

    accelerate launch examples/train.py                          # embedded default: S4DM on a small Hopper set
    accelerate launch examples/train.py --model_type dt --dataset hf_s4dm/fetchpush/random-v0
    accelerate launch --multi_gpu --num_processes 2 examples/train.py --max_steps 200   # 2 CPU processes
    python examples/train.py --help

Every flag is `hf_s4dm.training.train`'s (`hf-s4dm train --help`); the same run is
`accelerate launch -m hf_s4dm.training.train ...` or `hf-s4dm train ...`.
"""

from hf_s4dm.training.train import run

if __name__ == "__main__":
    run()
