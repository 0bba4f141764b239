"""Write ``d060_U41_mu05/paravision_scan/``: the d060 synthetic experiment as a ParaVision scan.

SYNTHETIC, not measured: the voxel signals of ``experiment.h5`` put back into k-space by the MRI
signal equation (no FFT: s_m = sum_v S_v exp(-2 pi i k_m x_v)) and written as a PV 6 scan folder
of a custom PFG method ``User:GranPFG``: ``acqp``, ``method`` (JCAMP-DX as ParaVision writes it)
and ``fid`` (GO_32BIT_FLOAT little endian, 1024-byte blocks, 64 read points for the 61 voxels:
``PVM_AntiAlias`` 64/61). The gradient list is ``GranEncGrad`` (mT/m, the signed encoding
amplitude g with p = gamma g delta Delta), delta ``GranDelta`` and Delta ``GranDELTA`` (ms), the
loop over the 64 steps is ``NR``. Import it with::

    granmri import-signal example_experiments/d060_U41_mu05/paravision_scan -o signal.h5 \\
        --grad-param GranEncGrad --grad-units mT/m --delta-param GranDelta \\
        --Delta-param GranDELTA --particle-radius-mm 0.3

which gives back ``experiment.h5`` to float32 rounding; positions are the uniform 127 um pixel
grid, equal to experiment.h5's but for the last, partial voxel at the outer wall (centre 7.635 mm
there, 7.6835 mm in the pixel grid). The JCAMP-DX and binary writer is the
test suite's (``tests/formats/instrument_writer.py``), so the example and the tests build scan
folders the same way. Run: ``python example_experiments/make_paravision_example.py [OUT_DIR]``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests" / "formats"))

from instrument_writer import write_scan  # noqa: E402

from granmri_core.formats.hdf5 import read_signal  # noqa: E402
from granmri_core.signal.models import GAMMA_PROTON  # noqa: E402

SCENE = HERE / "d060_U41_mu05"
NOTE = """SYNTHETIC ParaVision-style scan folder, not measured data.
Made by example_experiments/make_paravision_example.py from experiment.h5 (the d060_U41_mu05
synthetic experiment). Custom method User:GranPFG: gradient list GranEncGrad (mT/m, p = gamma g
delta Delta), GranDelta / GranDELTA (ms), the 64 gradient steps in NR.
"""


def main(out: Path = SCENE / "paravision_scan") -> Path:
    sig = read_signal(SCENE / "experiment.h5")
    delta, Delta = sig.attrs["delta_s"], sig.attrs["Delta_s"]
    voxel = float(sig.attrs["voxel_size_m"])
    grad = {"GranEncGrad": sig.p / (GAMMA_PROTON * delta * Delta) * 1e3,
            "GranDelta": delta * 1e3, "GranDELTA": Delta * 1e3}
    # a scanner's pixels are uniform: the last voxel of experiment.h5 (the 30 um of gap left at
    # the outer wall, centre 7.635 mm) is the partial-volume signal of the pixel centred 7.6835 mm
    grid = sig.position[0] + voxel * np.arange(sig.n_voxel)
    write_scan(out, sig.signal, grid, method="GranPFG", pv="6", word="float32",
               order="little", n_read=64, voxel=voxel, loop="NR", scale=1.0, grad=grad)
    (out / "SYNTHETIC.txt").write_text(NOTE)
    return out


if __name__ == "__main__":
    target = main(Path(sys.argv[1]) if len(sys.argv) > 1 else SCENE / "paravision_scan")
    size = sum(f.stat().st_size for f in target.iterdir())
    print(f"wrote {target} ({size / 1e3:.0f} kB)")
