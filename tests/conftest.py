import os

# torch and numba each bring an OpenMP runtime; spin-waiting workers starve each other on small CPUs
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

torch.set_num_threads(min(2, torch.get_num_threads()))
