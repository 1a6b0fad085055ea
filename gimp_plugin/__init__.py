"""The GIMP 3 plug-in (gimp_plugin/dhi/) and its headless runner."""
