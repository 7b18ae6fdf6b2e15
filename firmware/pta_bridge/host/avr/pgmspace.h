// Host stand-in: flash and RAM are one address space.
#pragma once
#include <string.h>
#define PROGMEM
#define memcpy_P memcpy
