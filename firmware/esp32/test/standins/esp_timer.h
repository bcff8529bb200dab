// STAND-IN (compile check only): ESP-IDF esp_timer.h.
#pragma once
#include <stdint.h>
int64_t esp_timer_get_time(void);
