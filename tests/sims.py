"""Small simulator configs the tests share: a 70 m street, six runs, a coarse scan (seconds)."""

from __future__ import annotations


def small_street(seed: int, boresight_rpy_deg: tuple[float, float, float], navigation: str = ""
                 ) -> str:
    """The TOML of a small drive; ``navigation`` is the body of its [navigation] section."""
    roll, pitch, yaw = boresight_rpy_deg
    text = (f"seed = {seed}\n[world]\nstreet_length_m = 70.0\n[drive]\nspeed_mps = 8.0\n"
            f"[scanner]\nline_rate_hz = 50.0\nangular_step_deg = 0.6\n"
            f"true_boresight_rpy_deg = [{roll}, {pitch}, {yaw}]\n")
    return text + (f"[navigation]\n{navigation}\n" if navigation else "")


def simulate_small(tmp_path_factory, name: str, text: str):
    """Simulate the config ``text`` into a fresh temporary folder (graphcal.simulate_drive)."""
    import graphcal

    root = tmp_path_factory.mktemp(name)
    (root / "sim.toml").write_text(text)
    return graphcal.simulate_drive(root / "sim.toml", root / "data")
