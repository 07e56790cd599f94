import os
import warnings

import matplotlib

matplotlib.use("Agg")
os.environ.setdefault("KNCONTROL_NO_PROGRESS", "1")
warnings.filterwarnings("ignore", module="do_mpc")
