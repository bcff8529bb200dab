// STAND-IN (compile check only): ESP-IDF 4.4 esp_task_wdt.h.
#pragma once
#include "esp_system.h"
#include "freertos/FreeRTOS.h"
esp_err_t esp_task_wdt_init(uint32_t timeout, bool panic);
esp_err_t esp_task_wdt_add(TaskHandle_t handle);
esp_err_t esp_task_wdt_reset(void);
