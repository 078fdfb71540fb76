"""A run: the time loop and everything that watches or resumes it.

``simulation``: the loop (steps, acceptance, failures, remeshes); ``stepcontrol``: the
step-size controller; ``observers``: history, run directory, frames, progress;
``checkpoint``: the state a resumed run continues from.
"""
