"""Analyses of trained policies (``icwm analyze <name>``): is Psi(T) a world model?

Each analysis writes ``analysis_<name>.md`` (plus CSV / PNG) into an output directory,
which ``icwm report`` appends to the evaluation report. See ``docs/analysis.md``.
"""
