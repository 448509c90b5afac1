# tclfleet offline dev-platform: the same compiler flags as firmware/Makefile.
# With a board: the ATmega328P via Debian's avr-gcc; without: the host (native) g++.
from SCons.Script import AlwaysBuild, Builder, Default, DefaultEnvironment

env = DefaultEnvironment()

if "BOARD" in env:
    board = env.BoardConfig()
    mcu = board.get("build.mcu")
    env.Replace(
        AR="avr-gcc-ar", AS="avr-gcc", CC="avr-gcc", CXX="avr-g++", GDB="avr-gdb", OBJCOPY="avr-objcopy",
        RANLIB="avr-gcc-ranlib", SIZETOOL="avr-size", ARFLAGS=["rc"],
        SIZEPROGREGEXP=r"^(?:\.text|\.data|\.bootloader)\s+(\d+).*",
        SIZEDATAREGEXP=r"^(?:\.data|\.bss|\.noinit)\s+(\d+).*",
        SIZECHECKCMD="$SIZETOOL -A -d $SOURCES",
        SIZEPRINTCMD="$SIZETOOL --mcu=$BOARD_MCU -C -d $SOURCES",
        PROGSUFFIX=".elf",
    )
    env.Append(
        ASFLAGS=["-x", "assembler-with-cpp", "-flto", f"-mmcu={mcu}"],
        CCFLAGS=["-Os", "-Wall", "-ffunction-sections", "-fdata-sections", "-flto", f"-mmcu={mcu}"],
        CFLAGS=["-std=gnu11", "-fno-fat-lto-objects"],
        CXXFLAGS=["-std=gnu++11", "-fno-exceptions", "-fno-threadsafe-statics", "-fpermissive"],
        CPPDEFINES=[("F_CPU", "$BOARD_F_CPU"), ("DECIMAL_DIG", "__DECIMAL_DIG__")],
        LINKFLAGS=["-Os", f"-mmcu={mcu}", "-Wl,--gc-sections", "-flto", "-fuse-linker-plugin"],
        LIBS=["m"],
        BUILDERS=dict(
            ElfToHex=Builder(action=env.VerboseAction(
                "$OBJCOPY -O ihex -R .eeprom $SOURCES $TARGET", "Building $TARGET"), suffix=".hex"),
        ),
    )
    program = env.BuildProgram()
    hexfile = env.ElfToHex("$BUILD_DIR/${PROGNAME}", program)
    env.Depends(hexfile, "checkprogsize")
    size = env.Alias("size", program, env.VerboseAction("$SIZEPRINTCMD", "Calculating size $SOURCE"))
    AlwaysBuild(size)
    Default([env.Alias("buildprog", hexfile), size])
else:
    env.Replace(CC="gcc", CXX="g++", AR="ar", RANLIB="ranlib", PROGNAME="program", SIZETOOL=None)
    env.Append(CCFLAGS=["-O2", "-Wall", "-Wextra"], CXXFLAGS=["-std=c++11"])
    program = env.BuildProgram()
    Default([env.Alias("buildprog", program)])
