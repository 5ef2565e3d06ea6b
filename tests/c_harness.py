"""The C99 port's test harness: compile ``twip_controller.h`` for a frozen configuration and run it
on a measurement sequence (shared by the frozen-runtime and robot-sensing tests)."""

import os
import shutil
import subprocess

import numpy as np
import pytest

from twipjax.control.c_export import c_header

HARNESS = r"""
#include <stdio.h>
#include "twip_controller.h"
int main(void) {
    twip_state s; twip_inputs in; twip_outputs o; double r0, r1;
    if (scanf("%lf %lf", &r0, &r1) != 2) return 2;
    twip_reset(&s, r0, r1);
    while (scanf("%lf %lf %lf %lf %lf %lf %lf %lf %lf %lf %lf", &in.v_ref, &in.yaw_rate_ref,
                 &in.wheel_angle[0], &in.wheel_angle[1], &in.pitch, &in.pitch_rate, &in.yaw_rate,
                 &in.imu_ax, &in.imu_az, &in.torque[0], &in.torque[1]) == 11) {
        twip_step(&s, &in, &o);
        printf("%.17g %.17g %d\n", o.torque[0], o.torque[1], o.fault);
    }
    return 0;
}
"""


def c_compiler():
    """The system C compiler; a reported skip (with the reason) if there is none, and a failure
    where ``TWIPJAX_REQUIRE_CC=1`` (CI installs one, so there the C99 port is always checked)."""
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        reason = "no C compiler (cc/gcc/clang) on PATH: the C99 port is not checked"
        if os.environ.get("TWIPJAX_REQUIRE_CC") == "1":
            pytest.fail(reason + " (TWIPJAX_REQUIRE_CC=1)")
        pytest.skip(reason)
    return cc


def compile_harness(directory, header: str, main: str = HARNESS):
    """Compile ``main`` against the header text ``header`` in ``directory`` (strict C99, warnings
    as errors); returns the binary's path."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "twip_controller.h").write_text(header)
    (directory / "main.c").write_text(main)
    subprocess.run([c_compiler(), "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic",
                    str(directory / "main.c"), "-lm", "-o", str(directory / "run")], check=True)
    return directory / "run"


def compile_controller(config, directory):
    """Build the harness for ``config`` in ``directory``."""
    return compile_harness(directory, c_header(config))


def run_binary(binary, inputs, rates):
    """(torques (n, 2), fault codes (n,)) of a compiled harness on an (n, 11) input sequence."""
    text = f"{float(rates[0])!r} {float(rates[1])!r}\n" + "\n".join(
        " ".join(repr(float(v)) for v in row) for row in inputs)
    res = subprocess.run([str(binary)], input=text, capture_output=True, text=True, check=True)
    out = np.loadtxt(res.stdout.splitlines()).reshape(-1, 3)
    return out[:, :2], out[:, 2].astype(int)


def run_c(config, inputs, rates, directory):
    return run_binary(compile_controller(config, directory), inputs, rates)
