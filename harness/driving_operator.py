"""An operator client in a process of its own, to be killed or frozen: it takes robot A as client
`doomed` (operator "Doomed") with a bus device `doomed` as source, prints "driving" and sends
ACTION at 50 Hz until it dies. `python -m harness.driving_operator ENDPOINT ACTION [DIMS]`:
ACTION 17 comma-separated floats, DIMS the dims it corrects (comma-separated; default all)."""

from __future__ import annotations

import sys
import time

import numpy as np

from harness.processes import OperatorClient, client_bus


def main(argv: list[str]) -> None:
    endpoint, action_text = argv[0], argv[1]
    dims = [int(d) for d in argv[2].split(",")] if len(argv) > 2 else None
    client = OperatorClient(client_bus(endpoint), "doomed")
    client.wait_console()
    if dims:
        taken = client.call("take_control", robot="A", operator="Doomed", dims=dims)
    else:
        taken = client.call("take_control", robot="A", operator="Doomed")
    assert taken.ok, taken.error
    assert client.call("select_source", source="bus:doomed").ok
    action = np.array([float(x) for x in action_text.split(",")])
    print("driving", flush=True)
    while True:
        client.teleop("doomed", "A", action)
        time.sleep(0.02)


if __name__ == "__main__":
    main(sys.argv[1:])
