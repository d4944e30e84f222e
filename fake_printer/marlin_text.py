"""What Marlin 2.1 prints at boot and for M115, as a host sees it."""

from __future__ import annotations

FIRMWARE_VERSION = "2.1.2.1"
BUILD_DATE = "Jul 14 2023"

# Capabilities a host may act on. AUTOREPORT_TEMP (M155), EMERGENCY_PARSER (M112 while the
# queue is full) and ADVANCED_OK are all emulated; the rest are reported off.
CAPABILITIES = {
    "SERIAL_XON_XOFF": 0,
    "BINARY_FILE_TRANSFER": 0,
    "EEPROM": 1,
    "VOLUMETRIC": 1,
    "AUTOREPORT_POS": 0,
    "AUTOREPORT_TEMP": 1,
    "PROGRESS": 0,
    "PRINT_JOB": 1,
    "AUTOLEVEL": 0,
    "RUNOUT": 0,
    "Z_PROBE": 0,
    "LEVELING_DATA": 0,
    "BUILD_PERCENT": 1,
    "SOFTWARE_POWER": 0,
    "TOGGLE_LIGHTS": 0,
    "CASE_LIGHT_BRIGHTNESS": 0,
    "EMERGENCY_PARSER": 1,
    "HOST_ACTION_COMMANDS": 0,
    "PROMPT_SUPPORT": 0,
    "SDCARD": 0,
    "REPEAT": 0,
    "SD_WRITE": 0,
    "AUTOREPORT_SD_STATUS": 0,
    "LONG_FILENAME": 0,
    "THERMAL_PROTECTION": 1,
    "MOTION_MODES": 0,
    "ARCS": 0,
    "BABYSTEPPING": 0,
    "CHAMBER_TEMPERATURE": 0,
    "COOLER_TEMPERATURE": 0,
    "MEATPACK": 0,
    "CONFIG_EXPORT": 0,
}


def banner_lines(cfg) -> list[str]:
    """`start` and the echo lines of a Marlin boot after a DTR (external) reset."""
    return [
        "start",
        "echo: External Reset",
        f"echo:Marlin {FIRMWARE_VERSION}",
        "echo: Last Updated: 2023-07-14 | Author: (fake_printer, simulated)",
        f"echo:Compiled: {BUILD_DATE}",
        f"echo: Free Memory: 2874  PlannerBufferBytes: {cfg.planner * 84}",
        "echo:V86 stored settings retrieved (649 bytes; crc 48318)",
        "echo:; Linear Units:",
        "echo:  G21 ; (mm)",
        "echo:; Temperature Units:",
        "echo:  M149 C ; Units in Celsius",
        "echo:; Steps per unit:",
        "echo:  M92 X{x:.2f} Y{y:.2f} Z{z:.2f} E{e:.2f}".format(**cfg.steps_per_mm),
        "echo:; Maximum feedrates (units/s):",
        "echo:  M203 X{x:.2f} Y{y:.2f} Z{z:.2f} E{e:.2f}".format(**cfg.max_feedrate_mm_s),
        "echo:; Acceleration (units/s2) (P<print-accel> R<retract-accel> T<travel-accel>):",
        f"echo:  M204 P{cfg.accel_mm_s2:.2f} R{cfg.accel_mm_s2:.2f} T{cfg.accel_mm_s2:.2f}",
    ]


def m115_lines(cfg) -> list[str]:
    caps = dict(CAPABILITIES)
    lines = [
        f"FIRMWARE_NAME:Marlin {FIRMWARE_VERSION} ({BUILD_DATE} 12:00:00) "
        "SOURCE_CODE_URL:github.com/MarlinFirmware/Marlin PROTOCOL_VERSION:1.0 "
        "MACHINE_TYPE:fake_printer EXTRUDER_COUNT:1 UUID:cede2a2f-41a2-4748-9b12-c55c62f367ff"
    ]
    caps["ADVANCED_OK"] = 1 if cfg.advanced_ok else 0
    caps["AUTOREPORT_TEMP"] = 1 if cfg.autoreport_temp else 0
    lines += [f"Cap:{name}:{value}" for name, value in caps.items()]
    return lines
