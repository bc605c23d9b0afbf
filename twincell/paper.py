"""The paper's published figures (../shared/paper.md, §4.2), one home for every table that sets ours beside them:
``bench/paper.py``'s report, the learning report, the closed-loop and real-cell benchmarks."""

from __future__ import annotations

from twincell.spec import D_F, D_S, D_T

__all__ = ["PARAMS", "TABLE2", "TABLE3", "TABLE4", "FIG11"]

# §4.2.1: the BO's result, the parameters every table below ran with.
PARAMS = {"D_T": D_T, "D_F": D_F, "D_S": D_S}

# The paper's Table 2: success rate, standard error, mean completion steps of the successful episodes.
TABLE2 = {
    "adaptive_ppo": {"pick_place": (0.945, 0.016, 586.7), "drawer_open": (0.995, 0.005, 298.5),
                     "light_switch": (0.975, 0.011, 323.5), "button_press": (0.98, 0.010, 383.2),
                     "cube_push": (0.985, 0.009, 323.7)},
    "ppo": {"pick_place": (0.66, 0.034, 895.4), "drawer_open": (0.905, 0.021, 387.8),
            "light_switch": (0.745, 0.031, 532.4), "button_press": (0.77, 0.030, 566.5),
            "cube_push": (0.945, 0.016, 390.2)},
    "adaptive_sac": {"pick_place": (0.875, 0.023, 643.5), "drawer_open": (0.96, 0.014, 360.7),
                     "light_switch": (0.945, 0.016, 348.6), "button_press": (0.94, 0.017, 356.5),
                     "cube_push": (0.92, 0.019, 382.8)},
    "sac": {"pick_place": (0.53, 0.035, 950.4), "drawer_open": (0.805, 0.028, 495.2),
            "light_switch": (0.665, 0.033, 618.7), "button_press": (0.705, 0.032, 586.0),
            "cube_push": (0.795, 0.029, 481.9)},
    "improved_sac": {"pick_place": (0.815, 0.028, 683.5), "drawer_open": (0.99, 0.007, 267.3),
                     "light_switch": (0.885, 0.023, 461.8), "button_press": (0.965, 0.013, 498.8),
                     "cube_push": (0.925, 0.019, 319.5)},
    "improved_ppo": {"pick_place": (0.705, 0.032, 672.8), "drawer_open": (0.925, 0.019, 333.5),
                     "light_switch": (0.955, 0.015, 512.2), "button_press": (0.91, 0.020, 343.6),
                     "cube_push": (0.96, 0.014, 299.4)},
}

# The paper's Table 3: adaptive PPO on other obstacles and motions (keyed OBSTACLE_MOTION), as Table 2's cells.
TABLE3 = {
    "plate-large_1d": {"pick_place": (0.895, 0.022, 640.5), "drawer_open": (0.99, 0.007, 363.7),
                       "light_switch": (0.95, 0.015, 353.3), "button_press": (0.935, 0.017, 361.3),
                       "cube_push": (0.965, 0.013, 433.1)},
    "bar_1d": {"pick_place": (0.93, 0.018, 618.4), "drawer_open": (0.965, 0.013, 398.9),
               "light_switch": (0.94, 0.017, 362.3), "button_press": (0.965, 0.013, 377.3),
               "cube_push": (0.97, 0.012, 412.9)},
    "plate_2d": {"pick_place": (0.915, 0.020, 622.7), "drawer_open": (0.96, 0.014, 406.3),
                 "light_switch": (0.935, 0.017, 345.0), "button_press": (0.95, 0.015, 417.9),
                 "cube_push": (0.975, 0.011, 423.5)},
    "plate_3d": {"pick_place": (0.895, 0.022, 640.2), "drawer_open": (0.925, 0.019, 428.1),
                 "light_switch": (0.905, 0.021, 334.4), "button_press": (0.955, 0.015, 445.7),
                 "cube_push": (0.93, 0.018, 459.6)},
}

# The paper's Table 4 (its physical cell, 30 episodes a row): success, overtime, collision, mean time (s).
TABLE4 = {
    ("pick_place", "1d"): (27, 3, 0, 11.7), ("pick_place", "2d"): (26, 3, 1, 12.5),
    ("drawer_open", "1d"): (29, 1, 0, 6.0), ("drawer_open", "2d"): (29, 1, 0, 8.1),
    ("light_switch", "1d"): (29, 0, 1, 6.5), ("light_switch", "2d"): (27, 2, 1, 6.9),
    ("button_press", "1d"): (28, 1, 1, 7.7), ("button_press", "2d"): (28, 2, 0, 8.4),
    ("cube_push", "1d"): (30, 0, 0, 6.4), ("cube_push", "2d"): (29, 1, 0, 8.5),
}

# Fig. 11: the range of pick_place success over the reward factor α ∈ [0.5, 1.2], per method (as the text reports it).
FIG11 = {"adaptive_ppo": (0.895, 0.945), "ppo": (0.525, 0.725), "adaptive_sac": (0.795, 0.875),
               "sac": (0.415, 0.60)}
