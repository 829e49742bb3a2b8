"""The simulated world behind the real services' contracts (``novaplan sim serve``).

``world_services`` holds the world and the simulated models, ``memory`` what they
rendered, ``controller`` the simulated FR3 on the file handoff, ``graspgen_server`` a
GraspGen-compatible ZMQ server. The HTTP apps that speak NovaPlan's service contracts
live in ``app/sim_serve`` (the core never imports a web framework).
"""
