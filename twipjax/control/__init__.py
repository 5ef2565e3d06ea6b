"""The controllers and what runs them on a robot.

:mod:`~twipjax.control.controller` is the paper's three controllers (PID, MTTE and the proposed
anti-slip law) as one differentiable JAX law with a temperature; :mod:`~twipjax.control.estimators`
its slip estimators (§3) and :mod:`~twipjax.control.schedule` its gain schedules.
:mod:`~twipjax.control.frozen` is the same law at temperature 0 in plain Python (no JAX), with its
JSON file format, and :mod:`~twipjax.control.c_export` its C99 port;
:mod:`~twipjax.control.defaults` holds the paper's constants, importable without JAX.
"""
