"""The fault-injection campaign (``tools/fault-campaign``) and the soak (``tools/soak``): a harness that runs
beltarmd on the simulated arm as its own process (:mod:`.harness`) and the scenarios (:mod:`.scenarios`)."""
