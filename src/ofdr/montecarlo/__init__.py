"""Monte Carlo check of a plan: noise families of the planned moments (:mod:`.noise`) and the
simulated closed loop with its report (:mod:`.validate`)."""
