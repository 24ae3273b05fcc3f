"""Render one food-court observation mid-episode (the robot carrying food from the instructed stall)
to docs/foodcourt.png, scaled up 4x (nearest). Run: python docs/render_foodcourt.py"""

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from runtime.envs.foodcourt import MAIN_REWARD, FoodCourtBatch
from runtime.envs.foodcourt.court import EMPTY

OUT = Path(__file__).resolve().parent / "foodcourt.png"
SCALE = 4


def main() -> None:
    env = FoodCourtBatch(1, MAIN_REWARD, seed=7, autoreset=False)
    obs, _ = env.reset(options={"stall": 2, "table": 3})
    while env.hands[0] == EMPTY:  # the expert fetches the food, then takes two steps towards the table
        obs, *_ = env.step(env.expert_actions())
    for _ in range(2):
        obs, *_ = env.step(env.expert_actions())
    image = obs[0].transpose(1, 2, 0)
    plt.imsave(OUT, np.kron(image, np.ones((SCALE, SCALE, 1), np.uint8)))
    print(f"wrote {OUT} ({image.shape[0] * SCALE} px square)")


if __name__ == "__main__":
    main()
