"""Train a DQN on CartPole as in Stable-Baselines3: learn, evaluate, save, load, predict.

    python examples/train_cartpole.py

3,000 steps, to run in seconds (a mean return of 475 takes the preset about 16,000).
"""

import gymnasium as gym

from hybrid_agent import DQN, evaluate_policy

model = DQN("cartpole", gym.make("CartPole-v1"), seed=0)  # a preset name and a Gymnasium env
model.learn(total_timesteps=3_000)
mean_reward, std_reward = evaluate_policy(model, "CartPole-v1", n_eval_episodes=5)
print(f"evaluation: {mean_reward:.1f} +/- {std_reward:.1f}")

model.save("cartpole-model")  # model.safetensors + meta.json
loaded = DQN.load("cartpole-model")

env = gym.make("CartPole-v1")
obs, _ = env.reset(seed=0)
episode_return, done = 0.0, False
while not done:
    action, _state = loaded.predict(obs, deterministic=True)
    obs, reward, terminated, truncated, _ = env.step(action)
    episode_return += float(reward)
    done = terminated or truncated
print(f"one episode with the loaded model: {episode_return:.0f}")
