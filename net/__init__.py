"""The network, installed as ``nhfleet.net``: graph, configuration, wire contract, emulator.

Layers (``tests/test_layers.py``: a module imports only its own layer and those below):

* 0 math: ``graph`` (Section 2.1: Laplacian, connectivity, consensus values), ``links`` (a
  graph's links in CSR order, what the law computes with), ``checks`` (finite numbers,
  integers, a log of bad input: a leaf every layer shares);
* 1 configuration: ``config/`` (the scenario, the ``[runtime]``, ``[network]``,
  ``[faults]`` and ``[[bridge]]`` tables, every field through one reader, and the checks of
  a run before any process starts); no Zenoh;
* 2 wire contract: ``wire`` (keys and one frozen dataclass per payload kind, docs/wire.md),
  ``session`` (Zenoh configuration, QoS, the mailbox), ``lifecycle``, ``scheduling``,
  ``lockstep`` (link model, grant ledger, gate, the in-process simulator), ``estop``;
* 3 processes: ``emulator`` (the network emulator and lockstep clock), ``router``.

The folders group by domain, not by layer: ``config/`` (1) imports ``nhfleet.agents``' math
(0: the law, the chained form, the errors), and the agent process (3) imports this folder's
wire contract (2). So ``agents/`` and ``net/`` depend on each other as folders, while every
import between their modules runs down the layers and no module does in a loop.
"""
