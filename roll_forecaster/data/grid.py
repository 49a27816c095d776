"""
The old import path of the grid's names, which now live in one module per idea (ROS-free).

Asynchronous sensor samples are put on the model grid t_k = k*dt by the live node and by the
offline tools (``train --bag``, ``evaluate bag``) with the same functions, so the node feeds the
model exactly the window that offline code computes from the same bag:

- ``ticks``: the grid times, the samples either side of each, the interpolation between them;
- ``gaps``: the gap rule, which spacing of a channel's samples is a dropout (``Cadence``,
  ``gap_flags``);
- ``assembler``: the live ``WindowAssembler``, windows tick by tick from bounded buffers;
- ``segments``: the offline ``segments_from_channels`` / ``segments_from_bag``.

This module owns nothing: it only keeps the few names below importable from here for code that
still uses ``roll_forecaster.data.grid``. New code imports from the modules above.
"""

from roll_forecaster.data.assembler import WindowAssembler  # now in data/assembler.py
from roll_forecaster.data.gaps import (  # now in data/gaps.py
    CADENCE_WINDOW, DEFAULT_MAX_GAP, GAP_FACTOR)
from roll_forecaster.data.segments import segments_from_bag  # now in data/segments.py

__all__ = ['CADENCE_WINDOW', 'DEFAULT_MAX_GAP', 'GAP_FACTOR', 'WindowAssembler',
           'segments_from_bag']
