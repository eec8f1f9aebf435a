"""The vehicle's physics, pure and seeded: quaternions, the vehicle file, rotors and mixer, the rigid
body, sensors and wind, and the roll-step fit. Imports nothing else of sitl."""
