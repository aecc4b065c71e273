"""hydrostat.output.provenance.machine: what a benchmark records of the machine."""
import json
import os

from hydrostat.fe.jit import native_target
from hydrostat.output.provenance import machine


def test_machine_names_the_cpu_and_the_vector_width_and_is_json():
    load = os.getloadavg()
    m = machine(load, note="x")
    assert m["cores"] == os.cpu_count() and m["note"] == "x"
    assert m["vector_bits"] == 8 * native_target().vector_bytes
    assert m["load_average_1_5_15min"]["start"] == list(load)
    if os.path.exists("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.split(":", 1)[0].strip() == "model name"]
        if names:
            assert m["cpu_model"] == names[0]
    json.dumps(m)
