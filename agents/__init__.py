"""Robot agents: the plant (2), the chained-form map (3)/(34) and the distributed law.

The modules ``plant``, ``chained`` and ``law`` are the math: they import numpy and
``nhfleet.net.graph`` only, never the runtime. The agent process lives in
``nhfleet.agents.process``.
"""
