"""The browser playground: a shared world stepped in its own thread, a viser scene, a JSON API, recordings."""
