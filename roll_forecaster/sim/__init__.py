"""
The simulator that stands in for the paper's CFD: waves, hull, BEM, hydrodynamics, motion, sensors.

Pierson-Moskowitz seas, capytaine BEM coefficients of a KCS-like hull (``data/``), a Cummins
time-domain solver with Ikeda roll damping and nonlinear restoring, sensor noise; ``scenarios``
runs one scenario, ``batch`` runs and writes a preset's, ``validation`` checks the result against
theory and the paper, ``validation_report`` writes that up. Independent of
``roll_forecaster.forecast``; no ROS.
"""
