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
    twip_state s; twip_inputs in; twip_outputs o; double r0, r1, v[11];
    if (scanf("%lf %lf", &r0, &r1) != 2) return 2;
    twip_reset(&s, (TWIP_REAL)r0, (TWIP_REAL)r1);
    while (scanf("%lf %lf %lf %lf %lf %lf %lf %lf %lf %lf %lf", &v[0], &v[1], &v[2], &v[3], &v[4],
                 &v[5], &v[6], &v[7], &v[8], &v[9], &v[10]) == 11) {
        in.v_ref = (TWIP_REAL)v[0]; in.yaw_rate_ref = (TWIP_REAL)v[1];
        in.wheel_angle[0] = v[2]; in.wheel_angle[1] = v[3];
        in.pitch = (TWIP_REAL)v[4]; in.pitch_rate = (TWIP_REAL)v[5]; in.yaw_rate = (TWIP_REAL)v[6];
        in.imu_ax = (TWIP_REAL)v[7]; in.imu_az = (TWIP_REAL)v[8];
        in.torque[0] = (TWIP_REAL)v[9]; in.torque[1] = (TWIP_REAL)v[10];
        twip_step(&s, &in, &o);
        printf("%.17g %.17g %d\n", (double)o.torque[0], (double)o.torque[1], o.fault);
    }
    return 0;
}
"""
"""Reads the initial wheel rates, then one line of the 11 inputs per period (as doubles, cast to
``TWIP_REAL``; the encoder angles stay double); prints the torques and the fault code."""

BATCH_HARNESS = r"""
#include <stdio.h>
#include "twip_controller.h"
#define MAXN 4096
static twip_state s[MAXN];
static double rates[2 * MAXN], v[11 * MAXN], out[3 * MAXN];
int main(void) {
    twip_inputs in; twip_outputs o; int n, j;
    if (fread(&n, sizeof n, 1, stdin) != 1 || n < 1 || n > MAXN) return 2;
    if (fread(rates, sizeof(double), (size_t)(2 * n), stdin) != (size_t)(2 * n)) return 3;
    for (j = 0; j < n; ++j) twip_reset(&s[j], (TWIP_REAL)rates[2 * j], (TWIP_REAL)rates[2 * j + 1]);
    while (fread(v, sizeof(double), (size_t)(11 * n), stdin) == (size_t)(11 * n)) {
        for (j = 0; j < n; ++j) {
            const double *x = v + 11 * j;
            in.v_ref = (TWIP_REAL)x[0]; in.yaw_rate_ref = (TWIP_REAL)x[1];
            in.wheel_angle[0] = x[2]; in.wheel_angle[1] = x[3];
            in.pitch = (TWIP_REAL)x[4]; in.pitch_rate = (TWIP_REAL)x[5]; in.yaw_rate = (TWIP_REAL)x[6];
            in.imu_ax = (TWIP_REAL)x[7]; in.imu_az = (TWIP_REAL)x[8];
            in.torque[0] = (TWIP_REAL)x[9]; in.torque[1] = (TWIP_REAL)x[10];
            twip_step(&s[j], &in, &o);
            out[3 * j] = (double)o.torque[0]; out[3 * j + 1] = (double)o.torque[1];
            out[3 * j + 2] = (double)o.fault;
        }
        if (fwrite(out, sizeof(double), (size_t)(3 * n), stdout) != (size_t)(3 * n)) return 4;
        fflush(stdout);
    }
    return 0;
}
"""
"""``n`` controllers side by side over binary pipes (for closed loops): an int ``n`` and ``2n``
initial wheel rates, then per period ``11n`` inputs in, ``3n`` outputs (torques, fault) out."""

SANITIZERS = ("-fsanitize=address,undefined,float-cast-overflow", "-fno-sanitize-recover=all",
              "-fno-omit-frame-pointer", "-g")
"""Test-only build: AddressSanitizer and UndefinedBehaviorSanitizer (plus float-to-int overflow),
any report aborts the process."""

SANITIZER_ENV = {"ASAN_OPTIONS": "abort_on_error=1:halt_on_error=1:detect_leaks=1",
                 "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1"}
"""The sanitizer runtime's options: stop at the first report."""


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


def compile_harness(directory, header: str, main: str = HARNESS, real: str = "double",
                    sanitize: bool = False):
    """Compile ``main`` against the header text ``header`` in ``directory`` (strict C99, warnings
    as errors); returns the binary's path. ``real="float"`` builds the single-precision runtime
    (``-DTWIP_REAL=float``, with ``-Wdouble-promotion -Wconversion``: no hidden double
    arithmetic); ``sanitize`` adds :data:`SANITIZERS` (at -O1)."""
    if real not in ("double", "float"):
        raise ValueError(f"real: 'double' or 'float', got {real!r}")
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "twip_controller.h").write_text(header)
    (directory / "main.c").write_text(main)
    flags = ["-std=c99", "-O1" if sanitize else "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic"]
    if real == "float":
        flags += ["-DTWIP_REAL=float", "-Wdouble-promotion", "-Wconversion"]
    if sanitize:
        flags += list(SANITIZERS)
    subprocess.run([c_compiler(), *flags, str(directory / "main.c"), "-lm", "-o",
                    str(directory / "run")], check=True)
    return directory / "run"


def sanitizer_env():
    """The environment a sanitized binary runs in (:data:`SANITIZER_ENV` over this one's)."""
    return {**os.environ, **SANITIZER_ENV}


def compile_controller(config, directory, real: str = "double", sanitize: bool = False):
    """Build the harness for ``config`` in ``directory``."""
    return compile_harness(directory, c_header(config), real=real, sanitize=sanitize)


def run_binary(binary, inputs, rates, env=None):
    """(torques (n, 2), fault codes (n,)) of a compiled harness on an (n, 11) input sequence; a
    sanitizer report (or any error) fails the run with the binary's stderr."""
    text = f"{float(rates[0])!r} {float(rates[1])!r}\n" + "\n".join(
        " ".join(repr(float(v)) for v in row) for row in inputs)
    res = subprocess.run([str(binary)], input=text, capture_output=True, text=True, env=env)
    assert res.returncode == 0 and not res.stderr, (res.returncode, res.stderr[-4000:])
    out = np.loadtxt(res.stdout.splitlines()).reshape(-1, 3)
    return out[:, :2], out[:, 2].astype(int)


def run_c(config, inputs, rates, directory, real: str = "double", sanitize: bool = False):
    binary = compile_controller(config, directory, real=real, sanitize=sanitize)
    return run_binary(binary, inputs, rates, env=sanitizer_env() if sanitize else None)


class BatchRuntime:
    """``n`` compiled controllers in one process (:data:`BATCH_HARNESS`), one period at a time."""

    def __init__(self, config, directory, rates, real: str = "double", sanitize: bool = False):
        binary = compile_harness(directory, c_header(config), BATCH_HARNESS, real, sanitize)
        rates = np.ascontiguousarray(rates, dtype=np.float64).reshape(-1, 2)
        self.n = len(rates)
        self.proc = subprocess.Popen([str(binary)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE,
                                     env=sanitizer_env() if sanitize else None)
        self.proc.stdin.write(np.int32(self.n).tobytes() + rates.tobytes())

    def step(self, inputs):
        """(torques (n, 2), fault codes (n,)) for one period's (n, 11) inputs."""
        self.proc.stdin.write(np.ascontiguousarray(inputs, dtype=np.float64).tobytes())
        self.proc.stdin.flush()
        raw = self.proc.stdout.read(24 * self.n)
        assert len(raw) == 24 * self.n, self.proc.stderr.read().decode()[-4000:]
        out = np.frombuffer(raw, dtype=np.float64).reshape(self.n, 3)
        return out[:, :2], out[:, 2].astype(int)

    def close(self):
        """End the process; its exit status must be 0 and its stderr empty (no sanitizer report)."""
        self.proc.stdin.close()
        code = self.proc.wait(timeout=30)
        err = self.proc.stderr.read().decode()
        assert code == 0 and not err, (code, err[-4000:])
