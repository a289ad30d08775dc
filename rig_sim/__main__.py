import sys

from rths_common.entry import rig_sim

sys.exit(rig_sim())
