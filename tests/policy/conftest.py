import torch

# Tiny models: a second thread only adds contention on the shared 2-core machine (a
# decode step took 2.5 s with 2 threads under load vs 0.1 s with one).
torch.set_num_threads(1)
