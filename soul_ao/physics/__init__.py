"""The AO physics and control core, in plain numpy/scipy, with no ROS dependency.

One module per loop stage, in the order the light travels: ``pupil`` and ``atmosphere`` (turbulence),
``asm`` and ``modal_basis`` (the adaptive secondary and its KL modes), ``detector``, ``pyramid``,
``shack_hartmann`` and ``linear_wfs`` (wavefront sensing), ``calibration`` (interaction matrix,
reconstructor), ``controller`` (SOUL's RTC), ``transfer`` (loop transfer functions), ``science``
(PSF and Strehl ratio) and ``loop`` (the lock-step loop that ties them together).
Units: optical path difference (OPD) in nm, time in s, lengths in m unless a name says otherwise.
"""
