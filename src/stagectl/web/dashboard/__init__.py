"""The browser dashboard (viser): the same view over the live stage and over a recording."""
