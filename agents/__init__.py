"""The robot, installed as ``nhfleet.agents``: its plant, chained form, law and process.

Layers (``tests/test_layers.py``: a module imports only its own layer and those below):

* 0 math: ``plant`` (Eq. 2), ``chained`` (Eqs. 3, 4, 34), ``law`` (Eqs. 17, 22, 27, 31 and
  Section 4: one law with parameters), ``plant_integrator`` (the plant over a period, its
  charts), ``sampled`` (one robot's period under sampled neighbours: a stepper with no I/O),
  ``held`` (its neighbours' samples and the hold between them),
  ``cstep`` with ``_cstep.c`` (the same period compiled), ``errors`` (every exception of the
  project). They import numpy, ``nhfleet.net.graph`` and ``nhfleet.net.links``, never the
  runtime.
* 3 processes: ``process``, the agent (``python -m nhfleet.agents.process``), with its
  jobs in ``periods`` (the period loop of both clocks), ``reporting`` (samples, status),
  ``rejoin`` (restarts), ``feedback`` (a vehicle's measured pose), ``checkpoint`` (the
  ``"wait"`` checkpoint file); ``forkserver`` (the preloaded parent agents fork from).

The folders group by domain, not by layer: the configuration (``nhfleet.net.config``,
layer 1) imports this folder's math, and the agent process (3) imports ``nhfleet.net``'s wire
contract (2). So ``agents/`` and ``net/`` depend on each other as folders, while every import
between their modules runs down the layers and no module does in a loop.
"""
