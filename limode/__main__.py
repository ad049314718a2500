"""`python -m limode ...` (and `torchrun --nproc-per-node N -m limode pretrain ...`)."""
import sys

from limode.cli import main

sys.exit(main())
