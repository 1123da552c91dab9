"""Physics layer: the forward model and what it is evaluated on.

``simulation`` (simulate, source models), ``effects`` (the effect catalogue),
``datasets`` (paper-sim, measured-like, trajectories, CSV import) and
``scenarios`` (concealed-effect recordings for the diagnosis benchmark).
Imports only the bottom layer (errors, rig, io, ``_core``).
"""
