"""Plain-Python 1D grid world of appendix A: s' = s + a + z, r = a + z."""


def rollout(z, moves):
    """Positions after each step and the rewards, for moves in {-1, +1}."""
    position, positions, rewards = 0.0, [], []
    for a, zt in zip(moves, z, strict=True):
        rewards.append(a + zt)
        position += a + zt
        positions.append(position)
    return positions, rewards
