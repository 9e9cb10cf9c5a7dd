"""The paper's simulation study (Goldhoorn et al. 2007): wall worlds, the simulator, the study.

- :mod:`alvimg.sim.worlds` - the four wall worlds of Table 1
- :mod:`alvimg.sim.simulate` - one simulated robot (and batches of them), :class:`SimSettings`
- :mod:`alvimg.sim.study` - Table 2 end to end (:func:`run_study`), built from
  :mod:`~alvimg.sim.parameters`, :mod:`~alvimg.sim.schedule`, :mod:`~alvimg.sim.stats`,
  :mod:`~alvimg.sim.plots`, :mod:`~alvimg.sim.claims` and :mod:`~alvimg.sim.reproduction`
"""
