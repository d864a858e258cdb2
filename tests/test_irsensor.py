import numpy as np
import pytest

from torchmap.sensing.irsensor import SharpIR, adc_u16_to_volts, volts_to_adc_u16


def test_power_law_roundtrip_and_datasheet_points():
    ir = SharpIR()
    d = np.linspace(4.0, 30.0, 50)
    np.testing.assert_allclose(ir.distance(ir.voltage(d)), d, rtol=1e-12, atol=0)
    # datasheet: about 0.4 V at 30 cm and about 2.25-3 V at 4 cm
    assert 0.35 < ir.voltage(30.0) < 0.45
    assert 2.2 < ir.voltage(4.0) < 3.2
    assert np.isnan(ir.distance([0.0, -1.0, np.nan])).all()


def test_read_u16_stretching_matches_mbed_rule():
    # the full-scale 12-bit code 4095 reads as 0xFFFF, zero as 0, mid code 2048 as 0x8008
    u = volts_to_adc_u16(np.array([0.0, 3.3, 3.3 * 2048 / 4096]))
    assert u.tolist() == [0, 0xFFFF, 0x8008]
    v = np.linspace(0.01, 3.29, 200)
    back = adc_u16_to_volts(volts_to_adc_u16(v))
    np.testing.assert_allclose(back, v, rtol=0, atol=3.3 / 4096)
    with pytest.raises(ValueError, match="u16"):
        adc_u16_to_volts(np.array([70000]))
