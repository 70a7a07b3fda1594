"""The hybrid digital twin (PV, motor, load, battery); no I/O.

Entry points: :class:`twin_runtime.twin.Twin` (shadow mode), :func:`twin_runtime.forward.simulate`
(forward mode), :func:`twin_runtime.fit.fit_model` (offline fitting) and
:mod:`twin_runtime.model` (the model file). See docs/TWIN.md.
"""
