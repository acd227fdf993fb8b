"""config/beltarm-vcan.yaml and beltarm-socketcan.yaml are the arm's config with only buses (and, for
emulation, the loop's rate and gains, the motors' CAN timeout and the reply-loss window and the silent-motor time) changed."""
from beltarmd.description.config import load_config
from conftest import DEFAULT_CONFIG, REPO


def test_bus_override_configs_change_only_buses_and_rate():
    base = load_config(DEFAULT_CONFIG)
    for name, channels, rate in (("beltarm-vcan.yaml", ["vcan0", "vcan1"], 50.0),
                                 ("beltarm-socketcan.yaml", ["can0", "can1"], base.control.rate_hz)):
        cfg = load_config(REPO / "config" / name)
        assert cfg.description_hash == base.description_hash  # same arm: the trajectory library applies
        assert [b.interface for b in cfg.buses.values()] == ["socketcan"] * 2
        assert [b.channel for b in cfg.buses.values()] == channels
        assert cfg.control.rate_hz == rate
        base_d, cfg_d = base.to_dict(), cfg.to_dict()
        for section in set(base_d) - {"buses", "control", "safety", "motor_types"}:
            assert cfg_d[section] == base_d[section], section
        for name_, motor_type in base_d["motor_types"].items():    # emulation: a longer CAN timeout, no other field
            changed_type = {k for k in motor_type if motor_type[k] != cfg_d["motor_types"][name_][k]}
            assert changed_type <= ({"can_timeout_s"} if name == "beltarm-vcan.yaml" else set()), name_
        safety = {k for k in base_d["safety"] if base_d["safety"][k] != cfg_d["safety"][k]}
        assert safety <= ({"max_reply_loss_fraction", "missing_reply_time_s", "goal_tolerance_rad", "goal_settle_time_s"}
                          if name == "beltarm-vcan.yaml" else set())
        changed = {k for k in base_d["control"] if base_d["control"][k] != cfg_d["control"][k]}
        # emulation only (the VM): a slower loop, its gains, no mlockall over 9p
        assert changed <= {"rate_hz", "reply_timeout_s", "lock_memory", "spin_us", "hold_kp_Nm_rad", "hold_kd_Nms_rad",
                           "motor_stiffness_Nm_rad",
                           "motor_damping_Nms_rad"}
