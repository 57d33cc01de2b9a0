"""The fleet in Foxglove: an MCAP file of a run, a live WebSocket stream, a layout.

Both the file (``nhfleet export DIR --mcap FILE``, :mod:`~nhfleet.foxglove.export`) and
the live stream (``nhfleet run --foxglove [PORT]``, :mod:`~nhfleet.foxglove.server`) are
written through the ``foxglove-sdk`` package with Foxglove's well-known schemas, on the
same topics (:mod:`~nhfleet.foxglove.scene` builds every message, once for both):

=========================== ================ ==============================================
topic                       schema           what
=========================== ================ ==============================================
``/robot/<i>/tf``           FrameTransform   frame ``world`` -> ``robot_<i>``: x, y, theta
``/robot/<i>/scene``        SceneUpdate      body, both steering wheels (at beta1, beta2),
                                             heading, label, in frame ``robot_<i>``
``/robot/<i>/state``        JSON schema      t, z, u, nu, margins, saturated: plottable
``/graph/edges``            SceneUpdate      a line per link j -> i, in frame ``world``
``/formation/target``       SceneUpdate      the formation's target points (formations)
``/network/stats``          JSON schema      per-link sent / delivered / dropped, totals
=========================== ================ ==============================================

:mod:`~nhfleet.foxglove.layout` writes the layout (a 3D view, plots of z, nu and the
margins, the network statistics) that opens these topics in Foxglove.
"""

from __future__ import annotations

__all__: list[str] = []
