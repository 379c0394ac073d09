import torch

# Tests are small: two threads match the 2-core CI machine and avoid oversubscription.
torch.set_num_threads(2)
