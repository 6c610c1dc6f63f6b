/*
 * Vulkan layer that lets SAPIEN 2 open a device that lacks VK_KHR_external_semaphore_fd.
 *
 * SAPIEN 2.2 always asks for VK_KHR_external_semaphore_fd (it is needed only for CUDA interop, which
 * the CPU path never uses). Mesa's lavapipe software device does not offer it, so device creation
 * fails with ErrorExtensionNotPresent. This layer advertises the extension in
 * vkEnumerateDeviceExtensionProperties and removes it from the list passed to vkCreateDevice.
 * Enable with VK_LAYER_PATH=<dir of the manifest> VK_INSTANCE_LAYERS=VK_LAYER_GP2E_external_semaphore_shim.
 */
#include <stdlib.h>
#include <string.h>
#include <vulkan/vk_layer.h>
#include <vulkan/vulkan.h>

#define SHIM_LAYER_NAME "VK_LAYER_GP2E_external_semaphore_shim"
#define SHIM_EXPORT __attribute__((visibility("default")))

static const char *const kFakedExtension = VK_KHR_EXTERNAL_SEMAPHORE_FD_EXTENSION_NAME;

/*
 * One instance chain is enough for SAPIEN. The next entry points are looked up while vkCreateInstance
 * runs: afterwards the loader answers lookups on the instance with the top of the chain (this layer).
 */
static PFN_vkGetInstanceProcAddr next_instance_proc_addr = NULL;
static PFN_vkGetDeviceProcAddr next_device_proc_addr = NULL;
static PFN_vkEnumerateDeviceExtensionProperties next_enumerate_device_extensions = NULL;

static VkResult VKAPI_CALL shim_CreateInstance(const VkInstanceCreateInfo *info,
                                               const VkAllocationCallbacks *allocator,
                                               VkInstance *instance) {
  VkLayerInstanceCreateInfo *link = (VkLayerInstanceCreateInfo *)info->pNext;
  while (link && !(link->sType == VK_STRUCTURE_TYPE_LOADER_INSTANCE_CREATE_INFO &&
                   link->function == VK_LAYER_LINK_INFO)) {
    link = (VkLayerInstanceCreateInfo *)link->pNext;
  }
  if (!link) return VK_ERROR_INITIALIZATION_FAILED;
  next_instance_proc_addr = link->u.pLayerInfo->pfnNextGetInstanceProcAddr;
  link->u.pLayerInfo = link->u.pLayerInfo->pNext;
  PFN_vkCreateInstance create =
      (PFN_vkCreateInstance)next_instance_proc_addr(VK_NULL_HANDLE, "vkCreateInstance");
  VkResult result = create(info, allocator, instance);
  if (result == VK_SUCCESS) {
    next_enumerate_device_extensions = (PFN_vkEnumerateDeviceExtensionProperties)next_instance_proc_addr(
        *instance, "vkEnumerateDeviceExtensionProperties");
  }
  return result;
}

static int has_faked_extension(const VkExtensionProperties *props, uint32_t count) {
  for (uint32_t i = 0; i < count; ++i) {
    if (strcmp(props[i].extensionName, kFakedExtension) == 0) return 1;
  }
  return 0;
}

static VkResult VKAPI_CALL shim_EnumerateDeviceExtensionProperties(VkPhysicalDevice device,
                                                                   const char *layer_name,
                                                                   uint32_t *count,
                                                                   VkExtensionProperties *props) {
  if (layer_name && strcmp(layer_name, SHIM_LAYER_NAME) == 0) {
    *count = 0;
    return VK_SUCCESS;
  }
  PFN_vkEnumerateDeviceExtensionProperties next = next_enumerate_device_extensions;
  if (layer_name) return next(device, layer_name, count, props);

  uint32_t real_count = 0;
  VkResult result = next(device, NULL, &real_count, NULL);
  if (result != VK_SUCCESS) return result;
  VkExtensionProperties *real = calloc(real_count + 1, sizeof(VkExtensionProperties));
  if (!real) return VK_ERROR_OUT_OF_HOST_MEMORY;
  result = next(device, NULL, &real_count, real);
  if (result != VK_SUCCESS && result != VK_INCOMPLETE) {
    free(real);
    return result;
  }
  uint32_t total = real_count;
  if (!has_faked_extension(real, real_count)) {
    strncpy(real[total].extensionName, kFakedExtension, VK_MAX_EXTENSION_NAME_SIZE - 1);
    real[total].specVersion = VK_KHR_EXTERNAL_SEMAPHORE_FD_SPEC_VERSION;
    ++total;
  }
  if (!props) {
    *count = total;
    free(real);
    return VK_SUCCESS;
  }
  uint32_t copied = *count < total ? *count : total;
  memcpy(props, real, copied * sizeof(VkExtensionProperties));
  *count = copied;
  free(real);
  return copied < total ? VK_INCOMPLETE : VK_SUCCESS;
}

static VkResult VKAPI_CALL shim_CreateDevice(VkPhysicalDevice physical_device,
                                             const VkDeviceCreateInfo *info,
                                             const VkAllocationCallbacks *allocator, VkDevice *device) {
  VkLayerDeviceCreateInfo *link = (VkLayerDeviceCreateInfo *)info->pNext;
  while (link && !(link->sType == VK_STRUCTURE_TYPE_LOADER_DEVICE_CREATE_INFO &&
                   link->function == VK_LAYER_LINK_INFO)) {
    link = (VkLayerDeviceCreateInfo *)link->pNext;
  }
  if (!link) return VK_ERROR_INITIALIZATION_FAILED;
  PFN_vkGetInstanceProcAddr gipa = link->u.pLayerInfo->pfnNextGetInstanceProcAddr;
  next_device_proc_addr = link->u.pLayerInfo->pfnNextGetDeviceProcAddr;
  link->u.pLayerInfo = link->u.pLayerInfo->pNext;

  const char **kept = calloc(info->enabledExtensionCount + 1, sizeof(char *));
  if (!kept) return VK_ERROR_OUT_OF_HOST_MEMORY;
  uint32_t kept_count = 0;
  for (uint32_t i = 0; i < info->enabledExtensionCount; ++i) {
    if (strcmp(info->ppEnabledExtensionNames[i], kFakedExtension) != 0) {
      kept[kept_count++] = info->ppEnabledExtensionNames[i];
    }
  }
  VkDeviceCreateInfo filtered = *info;
  filtered.enabledExtensionCount = kept_count;
  filtered.ppEnabledExtensionNames = kept;

  PFN_vkCreateDevice create = (PFN_vkCreateDevice)gipa(VK_NULL_HANDLE, "vkCreateDevice");
  VkResult result = create(physical_device, &filtered, allocator, device);
  free(kept);
  return result;
}

static PFN_vkVoidFunction shim_own_function(const char *name);

/* Internal entry points are static: the exported names would resolve to the loader's own trampolines. */
static PFN_vkVoidFunction VKAPI_CALL shim_GetDeviceProcAddr(VkDevice device, const char *name) {
  if (strcmp(name, "vkGetDeviceProcAddr") == 0) return (PFN_vkVoidFunction)shim_GetDeviceProcAddr;
  return next_device_proc_addr ? next_device_proc_addr(device, name) : NULL;
}

static PFN_vkVoidFunction VKAPI_CALL shim_GetInstanceProcAddr(VkInstance instance, const char *name) {
  PFN_vkVoidFunction own = shim_own_function(name);
  if (own) return own;
  return next_instance_proc_addr ? next_instance_proc_addr(instance, name) : NULL;
}

SHIM_EXPORT VKAPI_ATTR PFN_vkVoidFunction VKAPI_CALL vkGetDeviceProcAddr(VkDevice device,
                                                                         const char *name) {
  return shim_GetDeviceProcAddr(device, name);
}

SHIM_EXPORT VKAPI_ATTR PFN_vkVoidFunction VKAPI_CALL vkGetInstanceProcAddr(VkInstance instance,
                                                                           const char *name) {
  return shim_GetInstanceProcAddr(instance, name);
}

static PFN_vkVoidFunction shim_own_function(const char *name) {
  if (strcmp(name, "vkGetInstanceProcAddr") == 0) return (PFN_vkVoidFunction)shim_GetInstanceProcAddr;
  if (strcmp(name, "vkGetDeviceProcAddr") == 0) return (PFN_vkVoidFunction)shim_GetDeviceProcAddr;
  if (strcmp(name, "vkCreateInstance") == 0) return (PFN_vkVoidFunction)shim_CreateInstance;
  if (strcmp(name, "vkCreateDevice") == 0) return (PFN_vkVoidFunction)shim_CreateDevice;
  if (strcmp(name, "vkEnumerateDeviceExtensionProperties") == 0)
    return (PFN_vkVoidFunction)shim_EnumerateDeviceExtensionProperties;
  return NULL;
}

SHIM_EXPORT VKAPI_ATTR VkResult VKAPI_CALL
vkNegotiateLoaderLayerInterfaceVersion(VkNegotiateLayerInterface *interface) {
  if (interface->loaderLayerInterfaceVersion > 2) interface->loaderLayerInterfaceVersion = 2;
  interface->pfnGetInstanceProcAddr = shim_GetInstanceProcAddr;
  interface->pfnGetDeviceProcAddr = shim_GetDeviceProcAddr;
  interface->pfnGetPhysicalDeviceProcAddr = NULL;
  return VK_SUCCESS;
}
