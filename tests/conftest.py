import os
import sys

import torch

# Tests run single-threaded: small grids are dominated by per-op overhead, and on 2 cores intra-op threads
# fight the other test processes.
torch.set_num_threads(1)
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
