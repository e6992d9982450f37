#include <stdio.h>
#include <string.h>

#include "nexo.h"

int main(void) {
  nexo_runtime_config cfg;
  if (nexo_runtime_config_init(&cfg) != NEXO_STATUS_OK) return 1;
  printf("linked nexo %s, ABI %u\n", nexo_version(), (unsigned)NEXO_VERSION_NUMBER);
  return strlen(nexo_version()) > 0 ? 0 : 1;
}
