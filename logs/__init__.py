"""MCAP recording of everything the stack sees and decides, and offline replay."""
