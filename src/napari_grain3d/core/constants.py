"""Physical constants and the footprint width, in one place (Å).

Nothing here imports anything of the package: every module may use it.
"""

import math

__all__ = ["A_GRAPHENE_A", "CC_BOND_A", "HONEYCOMB_BOND_A", "MAX_BOND_A", "FOOTPRINT_RADIUS_A",
           "GAMMA_Z"]

A_GRAPHENE_A = 2.46             #: graphene's lattice constant (Å)
HONEYCOMB_BOND_A = A_GRAPHENE_A / math.sqrt(3)    #: the builders' exact honeycomb bond, 1.4203 Å
CC_BOND_A = 1.42                #: the nominal C–C bond (Å) the fit's moves and checks assume
MAX_BOND_A = 2.0                #: the paper's bond rule: atoms closer than this (Å) are bonded
FOOTPRINT_RADIUS_A = 2.5        #: an atom's image footprint is drawn out to this radius (Å)
GAMMA_Z = 1.6                   #: MAADF contrast ∝ ``Z**γ``: the exponent γ
