"""``hilctl sweep --scheduler``: a bad address is one clear error (exit 2) before Dask is asked,
and a cluster without workers ends the sweep with a message instead of waiting forever."""

from __future__ import annotations

import re

import pytest

from hilctl.cli import main
from hilctl.errors import UserError
from hilctl.offline.sweep import SweepSpec, run_sweep, scheduler_address

SPEC = SweepSpec({"gain": [1.0], "offset": [0.1], "delay_ms": [0.0], "initial_height_m": [1.3]},
                 0.2, {})


@pytest.mark.parametrize(("text", "url"), [
    ("127.0.0.1:8786", "tcp://127.0.0.1:8786"),
    ("tcp://sched.lab:8786", "tcp://sched.lab:8786"),
    ("tls://[::1]:8786", "tls://[::1]:8786"),
])
def test_a_good_address_is_the_url_dask_takes(text, url):
    assert scheduler_address(text) == url


@pytest.mark.parametrize(("text", "problem"), [
    ("127.0.0.1:notaport", "expected [tcp://]HOST:PORT with PORT a whole number in [1, 65535]"),
    ("127.0.0.1", "expected [tcp://]HOST:PORT"),
    (":8786", "expected [tcp://]HOST:PORT"),
    ("127.0.0.1:70000", "in [1, 65535]"),
    ("http://127.0.0.1:8786", "unknown protocol 'http'; allowed tcp, tls, ws, wss, ucx"),
])
def test_a_bad_address_names_the_problem(text, problem):
    with pytest.raises(UserError, match=re.escape(f"--scheduler '{text}': ")) as info:
        scheduler_address(text)
    assert problem in str(info.value)


def test_the_cli_exits_2_on_a_bad_port_whether_or_not_dask_is_installed(tmp_path, capsys):
    assert main(["sweep", "--scheduler", "127.0.0.1:notaport", "--duration-s", "0.2",
                 "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hilctl sweep: --scheduler '127.0.0.1:notaport': expected [tcp://]HOST")
    assert "Traceback" not in err


def test_a_non_positive_worker_timeout_is_refused(tmp_path):
    with pytest.raises(UserError, match="--worker-timeout-s 0: must be > 0"):
        run_sweep(SPEC, tmp_path, scheduler="127.0.0.1:8786", worker_timeout_s=0.0)


def test_a_cluster_without_workers_ends_the_sweep_with_a_message(tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=0, processes=False, protocol="tcp",
                                  dashboard_address=None) as cluster, \
            pytest.raises(UserError) as info:
        run_sweep(SPEC, tmp_path, scheduler=cluster.scheduler_address, progress=False,
                  worker_timeout_s=1.0)
    assert "no Dask worker for 1 s (--worker-timeout-s); 0 of 1 chunks finished" in \
        str(info.value)
