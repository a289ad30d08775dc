import sys

from rths_common.entry import rths

sys.exit(rths())
