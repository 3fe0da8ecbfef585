"""The AO physics and control core, in plain numpy/scipy, with no ROS dependency.

One module per loop stage, in the order the light travels: ``pupil`` and ``atmosphere`` (turbulence),
``asm`` and ``modal_basis`` (the adaptive secondary and its KL modes), ``detector``, ``pyramid``,
``shack_hartmann`` and ``linear_wfs`` (wavefront sensing), ``calibration`` (interaction matrix,
reconstructor), ``controller`` (SOUL's RTC), ``transfer`` (loop transfer functions), ``science``
(PSF and Strehl ratio). :mod:`soul_ao.system` assembles them, :mod:`soul_ao.stages` cuts them into
the four loop stages the nodes run, and :mod:`soul_ao.loop` runs those stages in one process.
Units: optical path difference (OPD) in nm, time in s, lengths in m unless a name says otherwise.
"""
