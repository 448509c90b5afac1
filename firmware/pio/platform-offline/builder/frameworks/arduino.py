# The Arduino AVR core and the Uno variant from Debian's arduino-core-avr package.
import os

from SCons.Script import DefaultEnvironment

env = DefaultEnvironment()
board = env.BoardConfig()
ROOT = os.environ.get("ARDUINO_AVR_DIR", "/usr/share/arduino/hardware/arduino/avr")
core = os.path.join(ROOT, "cores", board.get("build.core"))
variant = os.path.join(ROOT, "variants", board.get("build.variant"))
if not os.path.isdir(core):
    raise SystemExit(f"Arduino core not found at {core} (apt-get install arduino-core-avr)")

env.Append(
    CPPDEFINES=[("ARDUINO", 10819), "ARDUINO_ARCH_AVR"],
    CCFLAGS=board.get("build.extra_flags", "").split(),
    CPPPATH=[core, variant],
)
env.Prepend(LIBS=[env.BuildLibrary(os.path.join("$BUILD_DIR", "FrameworkArduino"), core)])
