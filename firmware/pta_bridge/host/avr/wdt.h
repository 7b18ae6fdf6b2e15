// Host stand-in: no hardware watchdog.
#pragma once
#define WDTO_250MS 4
inline void wdt_enable(int) {}
inline void wdt_reset() {}
