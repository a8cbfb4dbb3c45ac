"""The [cluster] table of a lab TOML: strict keys, the three TLS files together, paths from the lab file's folder;
the command line's flags over it; a refused scheduler is a one-line exit 2."""

from pathlib import Path

import pytest

from app.cli.main import main
from app.configs import LabConfigError
from app.quality.cluster_config import ClusterConfig, load_cluster_config

CONFIGS = Path(__file__).resolve().parents[3] / "configs"


def lab(tmp_path, body):
    path = tmp_path / "lab.toml"
    path.write_text(body)
    return path


def test_the_cluster_table_is_read_with_certificate_paths_from_the_lab_files_folder(tmp_path):
    cfg = load_cluster_config(lab(tmp_path, '[cluster]\nscheduler = "tls://c1:8786"\ntls_ca_file = "ca.pem"\n'
                                            'tls_cert = "certs/me.pem"\ntls_key = "/abs/key.pem"\n'))
    assert cfg == ClusterConfig(scheduler="tls://c1:8786", tls_ca_file=str(tmp_path / "ca.pem"),
                                tls_cert=str(tmp_path / "certs" / "me.pem"), tls_key="/abs/key.pem")


def test_a_lab_file_without_a_cluster_table_means_no_scheduler_and_no_tls():
    for name in ("lab-sim.toml", "lab-example.toml"):
        cfg = load_cluster_config(CONFIGS / name)
        assert cfg.scheduler == "" and not cfg.tls


def test_only_some_of_the_tls_files_is_a_one_line_error_naming_the_file_and_the_missing_key(tmp_path):
    path = lab(tmp_path, '[cluster]\ntls_ca_file = "ca.pem"\ntls_cert = "me.pem"\n')
    with pytest.raises(LabConfigError, match=rf"lab config {path}: cluster.tls_key: missing") as err:
        load_cluster_config(path)
    assert "\n" not in str(err.value)


def test_an_unknown_cluster_key_is_an_error_naming_it(tmp_path):
    with pytest.raises(LabConfigError, match="cluster.tls_ca: unknown key"):
        load_cluster_config(lab(tmp_path, '[cluster]\ntls_ca = "ca.pem"\n'))


def test_a_connect_timeout_that_is_not_positive_is_an_error(tmp_path):
    with pytest.raises(LabConfigError, match=r"cluster.connect_timeout: must be > 0"):
        load_cluster_config(lab(tmp_path, "[cluster]\nconnect_timeout = 0\n"))


def test_command_line_values_override_the_table():
    cfg = ClusterConfig(scheduler="tcp://127.0.0.1:1").overridden(scheduler="tcp://127.0.0.1:2", tls_cert=None)
    assert cfg.scheduler == "tcp://127.0.0.1:2" and cfg.tls_cert == ""


def test_cli_refuses_the_labs_scheduler_off_this_machine_without_tls_with_exit_2(tmp_path, capsys):
    path = lab(tmp_path, '[cluster]\nscheduler = "tcp://10.1.2.3:8786"\n')
    assert main(["reestimate", str(tmp_path), "--methods", "local", "--lab", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["refscan: error: refusing scheduler tcp://10.1.2.3:8786: 10.1.2.3 is not a loopback address and "
                   "no TLS is configured (an unauthenticated Dask scheduler runs anyone's code; use tls:// with "
                   "--tls-ca, --tls-cert, --tls-key, or a scheduler on 127.0.0.1; docs/reestimate.md)"]


@pytest.mark.parametrize("args, says", [
    (["--scheduler", "tls://10.1.2.3:8786"], "tls:// needs the lab's CA"),
    (["--scheduler", "tls://10.1.2.3:8786", "--tls-ca", "ca.pem"], "cluster.tls_cert: missing"),
    (["--scheduler", "10.1.2.3:8786"], "expected tcp://HOST:PORT or tls://HOST:PORT"),
])
def test_cli_refuses_a_scheduler_without_the_tls_it_needs_with_one_line_and_exit_2(args, says, tmp_path, capsys):
    assert main(["reestimate", str(tmp_path), "--methods", "local", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0]
