import os

# Tests never reach a hub: everything they use is made here from real simulators.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
# S4DecisionModel.step runs its graph eagerly here (the same function, the same numbers): compiling costs
# seconds per model shape and batch size. The tests marked `compiled` switch it on (tests/test_step_compiled.py).
os.environ.setdefault("HF_S4DM_COMPILE", "0")

# Tests run many tiny tensor ops (recurrent steps, short rollouts): one intra-op thread avoids OpenMP
# synchronisation costs that dominate at that size, and keeps timings stable on a shared 2-core machine.
os.environ.setdefault("OMP_NUM_THREADS", "1")
import torch  # noqa: E402

torch.set_num_threads(1)
