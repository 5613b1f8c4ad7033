"""Plain-Python discounted returns and GAE: loops over lists, obviously right."""


def discounted_returns(rewards, mask, gamma):
    out = [0.0] * len(rewards)
    g = 0.0
    for t in reversed(range(len(rewards))):
        g = rewards[t] * mask[t] + gamma * g * (mask[t + 1] if t + 1 < len(rewards) else 0.0)
        out[t] = g * mask[t]
    return out


def gae(rewards, values, mask, gamma, lam):
    n = len(rewards)
    out = [0.0] * n
    a = 0.0
    for t in reversed(range(n)):
        next_value = values[t + 1] * mask[t + 1] if t + 1 < n else 0.0
        delta = (rewards[t] + gamma * next_value - values[t]) * mask[t]
        a = delta + gamma * lam * a * (mask[t + 1] if t + 1 < n else 0.0)
        out[t] = a * mask[t]
    return out
