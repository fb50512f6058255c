"""Unit conversions. SI inside pdlor; these factors are used at the driver edge only."""

from __future__ import annotations

import math

MM_TO_M = 1e-3
M_TO_MM = 1e3
DEG_TO_RAD = math.pi / 180.0
RAD_TO_DEG = 180.0 / math.pi
NCM_TO_NM = 1e-2
NM_TO_NCM = 1e2
NMM_TO_NM = 1e-3
LBF_TO_N = 4.4482216152605
LBFIN_TO_NM = 0.1129848290276167
LBFFT_TO_NM = 1.3558179483314004
KGF_TO_N = 9.80665
GF_TO_N = 9.80665e-3
KGFCM_TO_NM = 9.80665e-2
KN_TO_N = 1e3
KNM_TO_NM = 1e3
KLBF_TO_N = 4448.2216152605
STANDARD_GRAVITY_M_S2 = 9.80665
