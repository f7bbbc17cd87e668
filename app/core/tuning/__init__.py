"""The tuning assistant (issue 11).

* :mod:`app.core.tuning.motor`    the motor model a user knows (params file) and the supply voltage
* :mod:`app.core.tuning.guard`    excitation safety: saturated duty or rate, joint near a limit -> STOP
* :mod:`app.core.tuning.friction` the friction fit (Coulomb + viscous per direction, gravity separated)
* :mod:`app.core.tuning.plant_id`, :mod:`~app.core.tuning.design`, :mod:`~app.core.tuning.autotune`:
  ``kardan tune`` (velocity plant per direction, loop-shaping design, A/B verification)

The experiments are test kinds (``app/core/testkinds/friction.py``, ``duty_step.py``), so they
are recorded, replayed and exported like any other test.  Nothing here reads the simulator:
only what the link reports and the params file's motor constants.
"""
