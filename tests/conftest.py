"""The plant's constants, typed in once for every test: Table 4 of Zhao, Shi & Huang (2016) and
the derived values docs/model.md prints. They are the independent numbers the twin is checked
against, so they are written here by hand, never read from the MJCF or from twin. Below them,
the fixtures several test modules share.

Import them with ``from conftest import ...`` (pytest puts tests/ on the path), or
``from tests.conftest import ...`` when tests/ is imported as a package. tests/oracle.py keeps
its own copy: it is the independent reference and imports nothing of the tests or the twin.
"""

from __future__ import annotations

import logging
import math
import signal

import pytest

# -- Table 4 --------------------------------------------------------------------------------
ALPHA_DEG, LAMBDA_DEG = 20.0, 5.0   # deg: pressure angle, lead angle
R_W, R_G = 0.04, 0.18               # m: worm and gear pitch radii
MU_S = 0.15                         # mesh friction coefficient
I_B, I_WG = 2.0, 90.0               # belt ratio, worm-gear ratio
TORQUE_LIMIT = 50.0                 # Nm, the motor's static torque (1FT7105)
JOINT_RANGE_DEG = (-120.0, 30.0)    # deg, the A-axis range
# spin inertias about their own axes (kg m²), by Table 4's names
J_W0, J_B2, J_M, J_E, J_B1 = 97.29e-4, 194.34e-4, 178e-4, 8.79e-4, 11.46e-4   # motor side
J_G0, J_S, J_C, J_F = 790.80e-4, 6.60, 5253.68e-4, 1890e-4                     # gear side
TABLE4_INERTIAS = {"J_w0": J_W0, "J_b2": J_B2, "J_m": J_M, "J_e": J_E, "J_b1": J_B1,
                   "J_g0": J_G0, "J_s": J_S, "J_c": J_C, "J_f": J_F}

# -- the load (the paper's 20 kg block at 0.5 m; standard gravity) -----------------------------
M, D, G = 20.0, 0.5, 9.80665        # kg, m, m/s²
MGD = M * G * D                     # Nm: m g d, the load torque at θ = 0 (98.0665)

# -- derived, computed here from the above (docs/model.md, "Derived values") --------------------
J_W = J_W0 + J_B2 + (J_M + J_E + J_B1) * I_B ** 2   # kg m², worm side: 0.108463
J_G = J_G0 + J_S + J_C + J_F                        # kg m², gear side: 7.393448
A = J_W * I_WG                                      # kg m²: 9.76167


def mesh_c1(mu: float = MU_S, alpha_deg: float = ALPHA_DEG, lambda_deg: float = LAMBDA_DEG,
            r_w: float = R_W, r_g: float = R_G) -> float:
    """C1 (worm drives the gear) as printed after eq. 1."""
    al, la = math.radians(alpha_deg), math.radians(lambda_deg)
    return r_w * (math.cos(al) * math.sin(la) + mu * math.cos(la)) / (
        r_g * (math.cos(al) * math.cos(la) - mu * math.sin(la)))


def mesh_c2(mu: float = MU_S, alpha_deg: float = ALPHA_DEG, lambda_deg: float = LAMBDA_DEG,
            r_w: float = R_W, r_g: float = R_G) -> float:
    """C2 (gear drives the worm; < 0: self-locking) as printed after eq. 1."""
    al, la = math.radians(alpha_deg), math.radians(lambda_deg)
    return r_w * (math.cos(al) * math.sin(la) - mu * math.cos(la)) / (
        r_g * (math.cos(al) * math.cos(la) + mu * math.sin(la)))


# μ above which the worm cannot drive the gear at all (C1 infinite): cos α cos λ / sin λ
MU_LOCK = math.cos(math.radians(ALPHA_DEG)) * math.cos(math.radians(LAMBDA_DEG)) / \
    math.sin(math.radians(LAMBDA_DEG))

# -- docs/model.md's derived values as printed (rounded there: compare with a tolerance) ------
PRINTED = {"J_w": 0.108463, "J_g": 7.393448, "A": 9.76167, "C1": 0.055692, "C2": -0.015810,
           "C0": 0.019442, "g1": 0.098295, "g2": 0.103683, "mgd": 98.0665}


# -- fixtures shared by test modules ---------------------------------------------------------


@pytest.fixture(scope="session")
def dask_scheduler():
    """The address of one Dask cluster on loopback, one worker process of one thread, for the
    whole session of this test process. Sweeps and searches whose property is not the
    cluster (its start, its worker count, its loss) pass ``--scheduler`` it instead of
    ``--workers 1``: the same one worker, without a cluster started and stopped per command
    (~3 s of wall time each). The cluster's own paths are tested with ``--workers``."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, processes=True, threads_per_worker=1,
                                  host="127.0.0.1", dashboard_address=None,
                                  silence_logs=logging.CRITICAL,
                                  scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}
                                  ) as cluster:
        yield cluster.scheduler_address


# -- order: the files whose tests take seconds each first ----------------------------------------
# pytest-xdist's worksteal splits the collected order between the two processes and lets an
# idle one take from the end of the other's queue: with the long tests first, what is left at
# the end is short, and neither process waits on a 20 s test started last. The order of the
# tests within a file, and which tests run, do not change.
SLOW_FIRST = ("test_packaging.py", "test_identify.py", "test_identify_belt.py",
              "test_identify_pool.py", "test_serve.py", "test_opcua.py",
              "test_sweep.py", "test_tune.py", "test_opcua_interop.py", "test_sweep_failures.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(SLOW_FIRST)))


def pytest_configure(config):
    """A shell starts a background job (``cmd &``, nohup) with SIGINT ignored, and Python
    then installs no KeyboardInterrupt handler: the Ctrl-C tests, and the viewers they stop
    with SIGINT (children inherit an ignored signal), need the handler a terminal's process
    has. Each xdist worker runs this too."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
