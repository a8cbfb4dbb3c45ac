"""DataOnlyClient: a failed task's exception is never unpickled, and the guard refuses a client it does not cover."""

import pytest

from app.quality.data_client import TASK_ERRED, DataOnlyClient, UnguardedClientError, check_guarded


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, host="127.0.0.1", protocol="tcp",
                      dashboard_address=None) as c:
        yield c


def fail():
    raise ValueError("boom")


def test_a_failed_task_is_recorded_with_fixed_text_not_its_exception(cluster):
    with DataOnlyClient(cluster.scheduler_address) as client:
        fut = client.submit(fail, pure=False)
        exc = fut.exception()
    assert type(exc) is Exception and str(exc) == TASK_ERRED


def test_the_guard_is_in_place_on_a_data_only_client(cluster):
    with DataOnlyClient(cluster.scheduler_address) as client:
        check_guarded(client)


def test_the_guard_refuses_a_stock_client(cluster):
    from distributed import Client

    with Client(cluster.scheduler_address) as client, pytest.raises(UnguardedClientError, match="key-in-memory"):
        check_guarded(client)
