"""The live side of twincell: camera sources, perception, bus nodes and the recorder."""
