// STAND-IN (compile check only): ESP-IDF 4.4 esp_system.h, the calls main.cpp uses.
#pragma once
#include <stdint.h>
typedef enum { ESP_RST_UNKNOWN = 0, ESP_RST_POWERON = 1 } esp_reset_reason_t;
esp_reset_reason_t esp_reset_reason(void);
uint32_t esp_random(void);
void esp_restart(void);
typedef int esp_err_t;
#define ESP_OK 0
